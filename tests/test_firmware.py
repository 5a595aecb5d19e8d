"""The Arduino sketches: built for the host against firmware/host (always) and for the ATmega328P
against the real Arduino core, run in simavr (where those are installed); their serial output is
decoded and compared with the sensor values the board handed them. Also the README's baud tables."""

import binascii
import re
import shutil
import struct
import subprocess
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from statistics import median

import pytest

from imubus_acquire.formats import make_decoder

REPO = Path(__file__).resolve().parents[1]
FIRMWARE = REPO / "firmware"
HOST = FIRMWARE / "host"
README = FIRMWARE / "README.md"
AVR_CORE = Path("/usr/share/arduino/hardware/arduino/avr")
SIMAVR_INCLUDE = Path("/usr/include/simavr")
U32 = 2**32
N_CHANNELS = {"acc_gyro": 5, "mpu6050": 6}
TEXT_FORMAT = {"acc_gyro": "acc_gyro", "mpu6050": "csv"}
SLOT_JITTER_US = 8  # micros() ticks in 4 us, and the loop polls it a few us apart
# On the simulated AVR the Timer0 and UART interrupts also delay the poll: measured up to 16 us.
SIM_JITTER_US = 24


def sketch_path(sketch: str) -> Path:
    return FIRMWARE / sketch / f"{sketch}.ino"


def defines(mode: str, rate: int | None = None, baud: int | None = None) -> list[str]:
    flags = [f"-DOUTPUT_{mode.upper()}"]
    if rate is not None:
        flags.append(f"-DRATE_HZ={rate}")
    if baud is not None:
        flags.append(f"-DBAUD={baud}")
    return flags


# --- reading what a sketch sent ---------------------------------------------------------------

def parse_frames(data: bytes, tail_ok: bool = False) -> list[tuple[int, int, tuple[int, ...]]]:
    """(seq, t_us, counts) of back-to-back frames, checked byte for byte against the layout."""
    out, i = [], 0
    while i < len(data):
        if tail_ok and len(data) - i < 13 + 2 * 8 and data[i:i + 2] == b"\xa5\x5a" and (
                len(data) - i < 11 or len(data) - i < 13 + 2 * data[i + 10]):
            break  # the run ended while the last frame was on its way out
        assert data[i:i + 2] == b"\xa5\x5a", f"no sync at byte {i}: {data[i:i + 16].hex()}"
        n = data[i + 10]
        assert 1 <= n <= 8 and data[i + 2] == 8 + 2 * n, f"bad length at byte {i}"
        assert data[i + 3] == 1, "version"
        frame = data[i:i + 13 + 2 * n]
        seq, t_us = struct.unpack_from("<HI", frame, 4)
        counts = struct.unpack_from(f"<{n}h", frame, 11)
        (crc,) = struct.unpack_from("<H", frame, 11 + 2 * n)
        assert crc == binascii.crc_hqx(frame[2:11 + 2 * n], 0xFFFF), f"CRC at byte {i}"
        out.append((seq, t_us, counts))
        i += len(frame)
    return out


def parse_lines(data: bytes, n: int, tail_ok: bool = False) -> list[tuple[None, int, tuple[int, ...]]]:
    """(None, t_us, counts) of text lines of n integers and micros()."""
    text = data.decode("ascii")
    lines = text.split("\n")
    assert lines[-1] == "" or tail_ok, f"unterminated last line {lines[-1]!r}"
    out = []
    for line in lines[:-1]:
        assert re.fullmatch(r"-?\d+(,-?\d+)*", line), f"not a line of integers: {line!r}"
        fields = [int(f) for f in line.split(",")]
        assert len(fields) == n + 1, line
        out.append((None, fields[-1], tuple(fields[:-1])))
    return out


def parse_output(sketch: str, mode: str, data: bytes, tail_ok: bool = False):
    if mode == "frame":
        return parse_frames(data, tail_ok)
    return parse_lines(data, N_CHANNELS[sketch], tail_ok)


def log_lines(err: str, tag: str) -> list[list[str]]:
    return [line.split()[1:] for line in err.splitlines() if line.split()[:1] == [tag]]


def adc_samples(err: str, tag: str, skip: int) -> list[tuple[int, ...]]:
    """The analogue values handed to the sketch, five per sample in channel order A0..A4."""
    reads = [(int(ch), int(v)) for ch, v, *_ in log_lines(err, tag)][skip:]
    samples = [reads[k:k + 5] for k in range(0, len(reads) - len(reads) % 5, 5)]
    for s in samples:
        assert [ch for ch, _ in s] == [0, 1, 2, 3, 4], f"channels read out of order: {s}"
    return [tuple(v for _, v in s) for s in samples]


def mpu_samples(err: str) -> list[tuple[int, ...]]:
    return [tuple(int(v) for v in fields[1:]) for fields in log_lines(err, "mpu_sample")]


def check_schedule(samples, period_us: int, frames: bool, jitter_us: int = SLOT_JITTER_US) -> int:
    """Each sample sits in its slot, t - t0 = (slot - slot0) * period (u32 wrap included): at its
    start within the jitter, or later inside it when the loop was late. Returns how many were late."""
    t0 = samples[0][1]
    seq0 = samples[0][0] if frames else 0
    late = 0
    for k, (seq, t, _) in enumerate(samples):
        slot = (seq - seq0) % 2**16 if frames else k
        offset = (t - t0 - slot * period_us) % U32
        offset = offset - U32 if offset > U32 // 2 else offset
        assert -jitter_us <= offset < period_us, f"sample {k} (slot {slot}) is {offset} us off its slot"
        late += offset > jitter_us
    return late


def check_project_decoder(fmt: str, data: bytes, samples, n: int):
    """The acquire service's own decoder (and auto) reads the stream with no error."""
    for name in (fmt, "auto"):
        dec = make_decoder(name)
        got = []
        for i in range(0, len(data), 61):  # a USB read hands over arbitrary chunks
            got += dec.feed(bytes(data[i:i + 61]))
        assert not +Counter(dec.errors), f"{name}: {dict(dec.errors)}"
        if name == "auto":
            assert dec.chosen == fmt, dec.reason
        assert [f.counts[:n] for f in got] == [s[2] for s in samples]
        assert [f.device_time_us for f in got] == [s[1] for s in samples]
        if fmt == "frame":
            assert [f.seq for f in got] == [s[0] for s in samples]


# --- host builds --------------------------------------------------------------------------------

@pytest.fixture(scope="session")
def host_build(tmp_path_factory):
    """build(sketch, flags) -> path of a host program: the sketch on the simulated board."""
    if not shutil.which("g++"):
        pytest.skip("no g++")
    out_dir = tmp_path_factory.mktemp("host")
    cache = {}

    def build(sketch: str, flags: list[str]) -> Path:
        key = (sketch, tuple(flags))
        if key not in cache:
            exe = out_dir / f"{sketch}-{len(cache)}"
            cmd = ["g++", "-std=gnu++11", "-O1", "-Wall", "-Wextra", "-Werror", f"-I{HOST}", *flags,
                   "-include", "Arduino.h", "-x", "c++", str(sketch_path(sketch)),
                   "-x", "none", str(HOST / "host_board.cpp"), "-o", str(exe)]
            r = subprocess.run(cmd, capture_output=True, text=True)
            assert r.returncode == 0, r.stderr
            cache[key] = exe
        return cache[key]

    return build


def run_host(exe: Path, **params) -> tuple[bytes, str]:
    r = subprocess.run([str(exe), *(f"{k}={v}" for k, v in params.items())], capture_output=True, timeout=30)
    err = r.stderr.decode()
    assert r.returncode == 0, err[-2000:]
    assert "error" not in [line.split()[0] for line in err.splitlines() if line], err
    return r.stdout, err


@pytest.mark.parametrize("mode", ["frame", "text"])
def test_acc_gyro_sends_every_sample_in_its_slot_across_the_micros_wrap(host_build, mode):
    exe = host_build("acc_gyro", defines(mode))  # the defaults: 1000 Hz, 500000 baud
    data, err = run_host(exe, run_us=60000, start_us=U32 - 20000)
    assert log_lines(err, "serial_begin") == [["500000"]]
    # EXTERNAL (0) is selected before the first conversion: AREF is wired to 3.3 V.
    assert err.index("analog_reference 0") < err.index("analog_read")
    expected = adc_samples(err, "analog_read", skip=4)  # setup() throws four conversions away
    samples = parse_output("acc_gyro", mode, data)
    assert len(samples) == len(expected) >= 58
    assert [s[2] for s in samples] == expected
    times = [s[1] for s in samples]
    assert any(b < a for a, b in zip(times, times[1:])), "the run should cross the u32 wrap"
    assert check_schedule(samples, 1000, frames=mode == "frame") == 0
    if mode == "frame":
        assert [s[0] for s in samples] == list(range(len(samples)))
    else:
        assert max(len(line) for line in data.split(b"\n")) + 1 <= 36
    assert log_lines(err, "max_write_block_us") == [["0"]]
    check_project_decoder("frame" if mode == "frame" else "acc_gyro", data, samples, 5)


def test_acc_gyro_late_loop_skips_slots_instead_of_bursting(host_build):
    exe = host_build("acc_gyro", defines("frame"))
    data, err = run_host(exe, run_us=40000, stall_at_us=20000, stall_us=3500)
    samples = parse_frames(data)
    steps = Counter(b[0] - a[0] for a, b in zip(samples, samples[1:]))
    assert steps[1] == len(samples) - 2 and len(steps) == 2, steps  # one jump over the stall
    (jump,) = set(steps) - {1}
    assert 3 <= jump <= 5
    # Each sample in a slot of its own: the first after the stall late inside its slot, the next
    # back at a slot's start, so one short step and no burst.
    assert check_schedule(samples, 1000, frames=True) == 1
    gaps = [(b[1] - a[1]) % U32 for a, b in zip(samples, samples[1:])]
    assert sum(g < 1000 - SLOT_JITTER_US for g in gaps) == 1


@pytest.mark.parametrize("mode, rate, baud, dlpf", [("frame", None, None, "01"), ("text", 200, 250000, "02")])
def test_mpu6050_configures_the_sensor_and_streams_its_counts(host_build, mode, rate, baud, dlpf):
    exe = host_build("mpu6050", defines(mode, rate, baud))
    data, err = run_host(exe, run_us=150000)  # past the auto decoder's probe at 200 Hz too
    lines = err.splitlines()
    # Internal pull-ups off after Wire.begin() turned them on, then 400 kHz.
    i = lines.index("wire_begin")
    assert lines[i + 1:i + 4] == ["digital_write 18 0", "digital_write 19 0", "wire_clock 400000"]
    writes = [" ".join(w) for w in log_lines(err, "i2c_write")]
    assert writes == ["6b 80", "6b 01", "19 00", f"1a {dlpf}", "1b 00", "1c 00"]
    assert log_lines(err, "mpu_regs") == [["19=00", f"1a={dlpf}", "1b=00", "1c=00", "6b=01"]]
    assert "mpu_stale_read" not in err
    expected = mpu_samples(err)
    samples = parse_output("mpu6050", mode, data)
    assert len(samples) == len(expected) >= 9
    assert [s[2] for s in samples] == expected
    assert any(-32768 in s[2] for s in samples)
    period = 1_000_000 // (rate or 1000)
    assert check_schedule(samples, period, frames=mode == "frame") == 0
    if mode == "text":
        assert max(len(line) for line in data.split(b"\n")) + 1 <= 53
    check_project_decoder("frame" if mode == "frame" else "csv", data, samples, 6)


def test_mpu6050_reconfigures_a_sensor_that_dropped_out(host_build):
    exe = host_build("mpu6050", defines("frame"))
    data, err = run_host(exe, run_us=60000, nack_from_us=170000, nack_for_us=5000)
    lines = err.splitlines()
    after = lines[lines.index("mpu_power_cycled"):]
    assert [" ".join(line.split()[1:]) for line in after if line.startswith("i2c_write")] == [
        "6b 01", "19 00", "1a 01", "1b 00", "1c 00"]
    assert "digital_write 13 1" in lines and lines[-4:] and "mpu_stale_read" not in err
    samples = parse_frames(data)
    assert [s[2] for s in samples] == mpu_samples(err)
    steps = Counter(b[0] - a[0] for a, b in zip(samples, samples[1:]))
    assert len(steps) == 2 and max(steps) >= 6, steps  # the slots without a sample are counted
    check_schedule(samples, 1000, frames=True)
    assert len(samples) >= 50


def test_mpu6050_without_a_sensor_sends_nothing_and_lights_the_led(host_build):
    exe = host_build("mpu6050", defines("frame"))
    data, err = run_host(exe, run_us=20000, mpu_absent=1)
    assert data == b""
    assert log_lines(err, "digital_write")[-1] == ["13", "1"]


@pytest.mark.parametrize("sketch, flags, message", [
    ("acc_gyro", defines("text", 1000, 115200), "BAUD cannot carry"),
    ("acc_gyro", defines("text", 320, 115200), "BAUD cannot carry"),  # exactly full
    ("mpu6050", defines("text"), "BAUD cannot carry"),                # 53 bytes at 1 kHz > 500000
    ("mpu6050", defines("frame", 1000, 250000), "BAUD cannot carry"),
    ("acc_gyro", ["-DOUTPUT_TEXT", "-DOUTPUT_FRAME"], "only one"),
    ("acc_gyro", defines("text", 300, 115200), None),
    ("mpu6050", defines("frame", 1000, 500000), None),
])
def test_configurations_the_link_cannot_carry_do_not_compile(sketch, flags, message):
    cmd = ["g++", "-std=gnu++11", "-fsyntax-only", f"-I{HOST}", *flags, "-include", "Arduino.h",
           "-x", "c++", str(sketch_path(sketch))]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if message is None:
        assert r.returncode == 0, r.stderr
    else:
        assert r.returncode != 0 and message in r.stderr, r.stderr


# --- the README's numbers ----------------------------------------------------------------------

def readme_table(heading_words: str) -> list[list[str]]:
    """The first markdown table after the line containing heading_words, as rows of cells."""
    lines = README.read_text().splitlines()
    start = next(i for i, line in enumerate(lines) if heading_words in line)
    rows = []
    for line in lines[start + 1:]:
        if line.startswith("|"):
            rows.append([c.strip() for c in line.strip("|").split("|")])
        elif rows:
            break
    return [r for r in rows if not set("".join(r)) <= set("-: ")]


def arduino_baud(baud: int, f_cpu: int = 16_000_000) -> tuple[int, bool, float]:
    """UBRR, U2X and the actual rate, the way the AVR core's HardwareSerial::begin() picks them."""
    ubrr, u2x = (f_cpu // 4 // baud - 1) // 2, True
    if (f_cpu == 16_000_000 and baud == 57600) or ubrr > 4095:
        ubrr, u2x = (f_cpu // 8 // baud - 1) // 2, False
    return ubrr, u2x, f_cpu / ((8 if u2x else 16) * (ubrr + 1))


def test_readme_baud_tables_recompute():
    worst = {
        "acc_gyro text": ",".join(["1023"] * 5 + [str(U32 - 1)]) + "\n",
        "csv text (MPU-6050)": ",".join(["-32768"] * 6 + [str(U32 - 1)]) + "\n",
    }
    sizes = {}
    for name, example, size in readme_table("Worst-case bytes per sample")[1:]:
        sizes[name] = int(size)
        if name in worst:
            assert example == f"`{worst[name][:-1]}\\n`" and int(size) == len(worst[name])
    assert sizes == {"acc_gyro text": 36, "csv text (MPU-6050)": 53,
                     "frame, N = 5 (Acc_Gyro)": 13 + 2 * 5, "frame, N = 6 (MPU-6050)": 13 + 2 * 6}
    for sketch, text_bytes, frame_bytes in (("acc_gyro", 36, 23), ("mpu6050", 53, 25)):
        source = sketch_path(sketch).read_text()
        assert re.findall(r"#define SAMPLE_BYTES (\d+)", source) == [str(text_bytes), str(frame_bytes)]

    header, *rows = readme_table("100 % busy")
    bauds = [int(b) for b in header[2:]]
    assert {r[0] for r in rows} == set(sizes)
    for name, size, *rates in rows:
        assert int(size) == sizes[name]
        assert [int(r) for r in rates] == [b // (10 * sizes[name]) for b in bauds], name

    header, *rows = readme_table("at most 75 % busy")
    names = header[1:]
    assert [n.replace(", N", " (").split(" (")[0] for n in names] == ["acc_gyro text", "csv text", "frame", "frame"]
    size_of = dict(zip(names, [36, 53, 23, 25]))
    for rate, *chosen in rows:
        for name, baud in zip(names, chosen):
            fits = [b for b in bauds if int(rate) * size_of[name] * 10 <= 0.75 * b]
            assert int(baud) == fits[0], (rate, name)

    for requested, ubrr, actual, error in readme_table("only divisors of 2 MHz")[1:]:
        want_ubrr, u2x, rate = arduino_baud(int(requested))
        assert ubrr.split()[0] == str(want_ubrr) and ("no U2X" in ubrr) == (not u2x), requested
        assert int(actual) == round(rate)
        want = round((rate / int(requested) - 1) * 100, 1)
        assert (float(error.replace(" %", "").replace("+", "")) if error != "0" else 0.0) == want, requested
    exact = [b for b in (250000, 460800, 500000, 921600, 1000000) if arduino_baud(b)[2] == b]
    assert exact == [250000, 500000, 1000000]


# --- real AVR builds and simavr ----------------------------------------------------------------

AVR_FLAGS = ["-mmcu=atmega328p", "-DF_CPU=16000000L", "-DARDUINO=10807", "-DARDUINO_AVR_UNO",
             "-DARDUINO_ARCH_AVR", f"-I{AVR_CORE}/cores/arduino", f"-I{AVR_CORE}/variants/standard",
             f"-I{AVR_CORE}/libraries/Wire/src", "-Os", "-ffunction-sections", "-fdata-sections", "-flto"]
AVR_CXX = ["-std=gnu++11", "-fpermissive", "-fno-exceptions", "-fno-threadsafe-statics"]


@pytest.fixture(scope="session")
def avr_build(tmp_path_factory):
    """build(sketch, flags) -> ELF for an Uno, against the installed Arduino AVR core and Wire."""
    if not (shutil.which("avr-g++") and (AVR_CORE / "cores/arduino/Arduino.h").exists()):
        pytest.skip("no avr-g++ / Arduino AVR core (Debian: gcc-avr avr-libc arduino-core-avr)")
    out = tmp_path_factory.mktemp("avr")
    sources = [p for p in (AVR_CORE / "cores/arduino").iterdir() if p.suffix in (".c", ".cpp", ".S")]
    sources = [p for p in sources if p.name != "WString.cpp"]  # String is unused (and this gcc rejects it)
    sources += [AVR_CORE / "libraries/Wire/src/Wire.cpp", AVR_CORE / "libraries/Wire/src/utility/twi.c"]

    def compile_one(src: Path) -> Path:
        obj = out / f"{src.name}.o"
        lang = {".c": ["avr-gcc", "-std=gnu11"], ".cpp": ["avr-g++", *AVR_CXX],
                ".S": ["avr-gcc", "-x", "assembler-with-cpp"]}[src.suffix]
        r = subprocess.run([*lang, "-c", *AVR_FLAGS, str(src), "-o", str(obj)], capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
        return obj

    with ThreadPoolExecutor(2) as pool:
        objects = list(pool.map(compile_one, sources))
    core = out / "core.a"
    subprocess.run(["avr-gcc-ar", "rcs", str(core), *map(str, objects)], check=True)
    cache = {}

    def build(sketch: str, flags: list[str]) -> Path:
        key = (sketch, tuple(flags))
        if key not in cache:
            name = f"{sketch}-{len(cache)}"
            # What the Arduino builder does to a sketch: Arduino.h first, then the .ino as C++.
            cpp = out / f"{name}.cpp"
            cpp.write_text(f'#include <Arduino.h>\n#line 1 "{sketch_path(sketch)}"\n' + sketch_path(sketch).read_text())
            r = subprocess.run(["avr-g++", "-c", *AVR_FLAGS, *AVR_CXX, "-Wall", "-Wextra", *flags, str(cpp),
                                "-o", str(out / f"{name}.o")], capture_output=True, text=True)
            assert r.returncode == 0 and "warning" not in r.stderr, r.stderr
            elf = out / f"{name}.elf"
            subprocess.run(["avr-gcc", "-Os", "-flto", "-fuse-linker-plugin", "-Wl,--gc-sections",
                            "-mmcu=atmega328p", "-o", str(elf), str(out / f"{name}.o"), str(core), "-lm"], check=True)
            cache[key] = elf
        return cache[key]

    return build


BUILDS = [("acc_gyro", defines("frame")), ("acc_gyro", defines("text")),
          ("mpu6050", defines("frame")), ("mpu6050", defines("text", 200, 250000))]


@pytest.mark.parametrize("sketch, flags", BUILDS)
def test_sketch_builds_for_the_atmega328p_and_fits(avr_build, sketch, flags):
    elf = avr_build(sketch, flags)
    r = subprocess.run(["avr-size", str(elf)], capture_output=True, text=True, check=True)
    text, data, bss = (int(v) for v in r.stdout.splitlines()[1].split()[:3])
    assert text + data <= 32256, "flash of an Uno beside its 512-byte bootloader"
    assert data + bss <= 1024, "RAM: leave half of the 2 KiB for the stack"


@pytest.fixture(scope="session")
def avr_board(tmp_path_factory, avr_build):
    """run(elf, ms) -> (serial bytes, log) from the sketch running in simavr."""
    if not (SIMAVR_INCLUDE / "sim_avr.h").exists() or not shutil.which("cc"):
        pytest.skip("no simavr (Debian: libsimavr-dev)")
    exe = tmp_path_factory.mktemp("sim") / "avr_board"
    r = subprocess.run(["cc", "-O2", str(FIRMWARE / "sim/avr_board.c"), f"-I{SIMAVR_INCLUDE}", "-lsimavr",
                        "-o", str(exe)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr

    def run(elf: Path, ms: int) -> tuple[bytes, str]:
        out = elf.with_suffix(f".{ms}.bin")
        r = subprocess.run([str(exe), str(elf), str(ms), str(out)], capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stderr[-2000:]
        return out.read_bytes(), r.stderr

    return run


@pytest.mark.parametrize("mode", ["frame", "text"])
def test_acc_gyro_on_simulated_avr_keeps_1khz(avr_build, avr_board, mode):
    data, err = avr_board(avr_build("acc_gyro", defines(mode)), 80)
    expected = adc_samples(err, "adc", skip=4)
    samples = parse_output("acc_gyro", mode, data, tail_ok=True)
    assert len(samples) >= 75 and [s[2] for s in samples] == expected[:len(samples)]
    # No slot lost (text has no seq: the times say it), each in place: the CPU keeps up at 1 kHz.
    gaps = [(b[1] - a[1]) % U32 for a, b in zip(samples, samples[1:])]
    assert max(gaps) <= 1000 + SIM_JITTER_US
    assert check_schedule(samples, 1000, frames=mode == "frame", jitter_us=SIM_JITTER_US) == 0
    if mode == "frame":
        assert [s[0] for s in samples] == list(range(len(samples)))
    # One analogRead(): 13 ADC clocks at 16 MHz / 128 = 104 us, plus the call.
    cycles = [int(c) for _, _, c in log_lines(err, "adc")][4:]
    per_read_us = median(b - a for k, (a, b) in enumerate(zip(cycles, cycles[1:])) if k % 5 != 4) / 16
    assert 104 <= per_read_us <= 115, per_read_us
    check_project_decoder("frame" if mode == "frame" else "acc_gyro", data, samples, 5)


def test_acc_gyro_on_simulated_avr_cannot_keep_2khz(avr_build, avr_board):
    data, err = avr_board(avr_build("acc_gyro", defines("frame", 2000, 1000000)), 60)
    samples = parse_frames(data, tail_ok=True)
    steps = Counter(b[0] - a[0] for a, b in zip(samples, samples[1:]))
    # Five conversions and a frame outlast the 0.5 ms period: about every other slot is skipped.
    assert set(steps) <= {1, 2} and steps[2] >= len(samples) // 3, steps
    span_us = (samples[-1][1] - samples[0][1]) % U32
    rate_hz = (len(samples) - 1) * 1e6 / span_us
    assert 1000 < rate_hz < 1300, rate_hz


@pytest.mark.parametrize("mode, rate, baud", [("frame", None, None), ("text", 200, 250000)])
def test_mpu6050_on_simulated_avr(avr_build, avr_board, mode, rate, baud):
    data, err = avr_board(avr_build("mpu6050", defines(mode, rate, baud)), 260)
    dlpf = "01" if rate is None else "02"
    assert [" ".join(w) for w in log_lines(err, "i2c_write")] == ["6b 80", "6b 01", "19 00", f"1a {dlpf}", "1b 00", "1c 00"]
    assert "mpu_stale_read" not in err
    samples = parse_output("mpu6050", mode, data, tail_ok=True)
    expected = mpu_samples(err)
    assert len(samples) >= (90 if rate is None else 18) and [s[2] for s in samples] == expected[:len(samples)]
    assert check_schedule(samples, 1_000_000 // (rate or 1000), frames=mode == "frame", jitter_us=SIM_JITTER_US) == 0
    if mode == "frame":
        assert [s[0] for s in samples] == list(range(len(samples)))
    check_project_decoder("frame" if mode == "frame" else "csv", data, samples, 6)
