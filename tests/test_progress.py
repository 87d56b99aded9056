"""What the launcher says while training runs: the time left, and when the learner sets the pace."""

import os

from hil.app.progress import TrainingProgress


def test_the_time_left_comes_after_30_s_from_the_recent_rate_and_stays_current():
    p = TrainingProgress(total_steps=20_000, utd=4, after_training_s=180.0, t0=0.0)
    assert p.update(2.0, 100, 0, 0.0) == ("", [])  # too early to say
    suffix = ""
    for t in range(4, 62, 2):  # 50 steps/s
        suffix, _ = p.update(float(t), 50 * t, 0, 0.0)
    assert p.eta_s(60.0) == 20_000 / 50 - 60
    assert suffix == "  ~5.7 min of training left + ~3.0 min after"
    for t in range(62, 122, 2):  # the rate halves: the estimate follows within the window
        p.update(float(t), 3000 + 25 * (t - 60), 0, 0.0)
    assert abs(p.eta_s(120.0) - (20_000 - 4500) / 25) < 1.0


def test_actors_waiting_for_the_learner_are_said_every_two_minutes():
    p = TrainingProgress(total_steps=20_000, utd=4, t0=0.0)
    notes = []
    for t in range(0, 300, 2):  # the actors wait 1.2 s of every 2 s
        notes += [line for line in p.update(float(t), 10 * t, 150 * t, 0.6 * t)[1] if "sets the pace" in line]
    assert len(notes) == 3 and "waited 60% of the last" in notes[0] and "150 critic updates/s at UTD 4" in notes[0]
    quiet = TrainingProgress(total_steps=20_000, utd=4, t0=0.0)
    assert not any(quiet.update(float(t), 10 * t, 150 * t, 0.1 * t)[1] for t in range(0, 92, 2))


def test_more_torch_threads_than_cores_is_refused_in_one_line(tmp_path):
    import subprocess
    import sys

    from hil.proc import host_cores

    n = host_cores() + 1
    r = subprocess.run([sys.executable, "-m", "hil.app.cli", "block", "run", "--set", f"learner.torch_threads={n}",
                        "--out", str(tmp_path / "b")], capture_output=True, text=True, timeout=120,
                       env={**os.environ, "PYTHONSAFEPATH": "1"})
    assert r.returncode == 1 and r.stderr.strip().splitlines() == [
        f"hil block run: learner.torch_threads = {n} is more than this host's {n - 1} cores"], r.stderr
    assert not (tmp_path / "b").exists()  # refused before anything ran
    r = subprocess.run([sys.executable, "-m", "hil.learner", "--set", f"learner.torch_threads={n}",
                        "--out", str(tmp_path / "l")],
                       capture_output=True, text=True, timeout=120, env={**os.environ, "PYTHONSAFEPATH": "1"})
    assert r.returncode == 2 and "more than this host's" in r.stderr and not (tmp_path / "l").exists()


def test_the_learner_gets_cores_of_its_own_when_the_host_has_one_to_spare():
    from hil.proc import cpu_layout

    assert cpu_layout(1, [0, 1]) == {"learner": [1], "others": [0]}
    assert cpu_layout(2, [0, 1, 2, 3]) == {"learner": [2, 3], "others": [0, 1]}
    assert cpu_layout(2, [0, 1]) is None and cpu_layout(1, [0]) is None  # nothing left for the rest


def test_pinning_moves_threads_already_running_and_those_started_after(tmp_path):
    import subprocess
    import sys

    from hil.proc import host_cores

    if host_cores() < 2:
        import pytest

        pytest.skip("one core: nothing to pin apart")
    script = """
import os, threading, time
from hil.proc import pin_threads
stop = threading.Event()
early = threading.Thread(target=stop.wait); early.start()
first = min(os.sched_getaffinity(0))
pin_threads({first})
late = threading.Thread(target=stop.wait); late.start()
time.sleep(0.1)
sets = {open(f"/proc/self/task/{t}/status").read().split("Cpus_allowed_list:")[1].split()[0] for t in os.listdir("/proc/self/task")}
stop.set(); early.join(); late.join()
print(len(os.listdir("/proc/self/task")), sets == {str(first)})
"""
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60,
                       env={**os.environ, "PYTHONSAFEPATH": "1"})
    assert r.returncode == 0 and r.stdout.split()[-1] == "True", r.stdout + r.stderr
