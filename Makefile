# Two commands do all the set-up: `make demo` (the pipeline on a simulated IMU) and `make test`.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
PACKAGES := libs/contract services/acquire services/calibrate services/fuse services/viz services/record cli
STAMP := $(VENV)/.installed

.PHONY: demo test bench clean rust-example

$(STAMP): constraints.txt $(addsuffix /pyproject.toml,$(PACKAGES))
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --disable-pip-version-check -c constraints.txt \
		$(addprefix -e ,$(PACKAGES)) pytest pytest-timeout hypothesis mcap mcap-ros2-support websockets
	$(BIN)/imubus precompile  # about a minute once, so that no service compiles at its first start
	touch $@

demo: $(STAMP)
	$(BIN)/imubus up --source sim --algorithm inertial,starlino,starlino_plus,vqf --rrd imubus-demo.rrd

test: $(STAMP)
	$(BIN)/python -m pytest

bench: $(STAMP)
	$(BIN)/python bench/latency.py --rate 200
	$(BIN)/python bench/latency.py --rate 1000 --batch 10
	$(BIN)/python bench/record.py

# The Rust fusion example (examples/external_fuse/rust), built outside the tree where its test finds it;
# needs cargo and crates.io, about 15 minutes the first time on two cores.
rust-example:
	CARGO_TARGET_DIR=$${IMUBUS_RUST_TARGET_DIR:-$$HOME/.cache/imubus/external-fuse-rust} \
		cargo build --release --locked --manifest-path examples/external_fuse/rust/Cargo.toml

clean:
	rm -rf $(VENV) imubus-demo.rrd
