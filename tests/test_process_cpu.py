"""The launcher's CPU accounting per process (`hil.proc.ProcessCpu`), on real child processes."""

import subprocess
import sys
import time

from hil.proc import ProcessCpu, cpu_seconds

BUSY = "import time\nt = time.process_time()\nwhile time.process_time() - t < {s}: pass\ntime.sleep(30)"


def _busy(seconds: float) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, "-c", BUSY.format(s=seconds)])
    deadline = time.monotonic() + 30
    while (cpu_seconds(p.pid) or 0.0) < seconds and time.monotonic() < deadline:
        time.sleep(0.05)
    return p


def test_a_restarted_process_keeps_its_ended_incarnations_cpu_and_a_resumed_block_its_earlier_runs():
    meter = ProcessCpu({"a0": 2.0, "launcher": 1.5})  # a resumed block's earlier run
    first = _busy(0.4)
    try:
        s1 = meter.sample({"a0": first.pid})
        assert 2.4 <= s1["a0"] < 2.4 + 0.5  # the earlier run + this incarnation's ≥ 0.4 s
        assert s1["launcher"] >= 1.5 + time.process_time() - 0.01
    finally:
        first.kill(), first.wait()
    assert cpu_seconds(first.pid) is None
    gone = meter.sample({"a0": first.pid})  # a process gone keeps its last sample
    assert gone["a0"] == s1["a0"]
    meter.restarted("a0")
    second = _busy(0.3)
    try:
        s2 = meter.sample({"a0": second.pid, "keeper": second.pid})
    finally:
        second.kill(), second.wait()
    assert s2["a0"] >= s1["a0"] + 0.3 and s2["keeper"] >= 0.3
