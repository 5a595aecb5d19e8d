"""`imubus precompile` leaves nothing for calibrate or fuse to compile when they start and take their first batches."""

import subprocess
import sys
import textwrap

from imubus_fuse import filters

# What the services run at start and on their first batches, with numba's compilations recorded.
START = textwrap.dedent("""
    import logging
    from types import SimpleNamespace
    import numpy as np
    from numba.core import event
    from imubus_calibrate.profiles import load_profile
    from imubus_calibrate.service import LiveCalibration
    from imubus_calibrate.stillness import StillLimits
    from imubus_contract import codec, messages
    from imubus_fuse import attitude, filters
    from imubus_fuse.service import warm

    svc = SimpleNamespace(log=logging.getLogger("test"), detail=None, count=lambda *a: None, drop=lambda *a: None,
                          count_seen=lambda *a: None)
    with event.install_recorder("numba:compile") as compiled:
        cal = LiveCalibration(svc, load_profile("acc_gyro"), StillLimits(), measure=False)
        raw = messages.empty(messages.Kind.RAW, 10)
        raw["t_sensor_ns"] = np.arange(1, 11) * 1_000_000
        out = codec.view(cal.process(codec.encode(messages.Kind.RAW, raw), len(raw))[0])[1]
        cal.finish()
        for name in filters.names():
            if not filters.get(name).offline_only:
                f = filters.create(name)
                warm(f)
                runner = attitude.Runner(f)
                for i in range(2):  # the first message starts the filter, the next is the usual one
                    runner.fuse(codec.encode(messages.Kind.CALIBRATED, out[i:i + 1]),
                                codec.new_payload(messages.Kind.ATTITUDE, 1))
                # A message of several samples, as the service fuses it: decoded, into a payload of as many.
                attitude.Runner(f).fuse(codec.decode(codec.encode(messages.Kind.CALIBRATED, out))[1],
                                        codec.new_payload(messages.Kind.ATTITUDE, len(out)))
    print(sorted({e.data["dispatcher"].py_func.__qualname__ for _, e in compiled.buffer}))
""")


def test_after_precompile_the_services_compile_nothing_at_start():
    run = subprocess.run([sys.executable, "-m", "imubus", "precompile"], capture_output=True, text=True, timeout=900)
    assert run.returncode == 0, run.stderr[-3000:]
    for name in filters.names():
        assert f"fuse: {name} (" in run.stderr, run.stderr
    start = subprocess.run([sys.executable, "-c", START], capture_output=True, text=True, timeout=300)
    assert start.returncode == 0, start.stderr[-3000:]
    assert start.stdout.strip() == "[]", f"compiled at start: {start.stdout}"
