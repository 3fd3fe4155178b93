import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from rollout.pointmass import DeltaSpec, build_runtime, write_tau
from tvaudit.rollout.conditions import FileHasher, make_condition
from tvaudit.rollout.engine import Engine, Request
from tvaudit.rollout.executors import make_executor
from tvaudit.rollout.runtime import RuntimeSpec
from tvaudit.rollout.store import ResultsStore

TESTS_DIR = str(Path(__file__).resolve().parents[1])
SKILLS = ("s0", "s1", "s2")


def requests(tmp_path, hasher):
    identity = build_runtime(3).identity
    reqs = [Request(make_condition("baseline", None, identity, hasher), SKILLS, tuple(range(8)))]
    for k in range(3):
        tau = write_tau(tmp_path / f"tau{k}.safetensors", 3, k, leak=0.2)
        for a in (0.6, 1.0):
            c = make_condition(f"neg_s{k}_{a}", DeltaSpec(vector=tau, alpha=a), identity, hasher, target=f"s{k}")
            reqs.append(Request(c, SKILLS, tuple(range(8))))
    return reqs


def outcomes(store):
    return sorted((e.key, e.success, e.steps, e.error, e.attempt) for e in store.episodes())


def run_with(kind, tmp_path, **kw):
    rs = RuntimeSpec("rollout.pointmass:build_runtime", {"n_skills": 3, "faults": {"s1/3": "broken"}},
                     "rollout.pointmass:apply_delta")
    path = tmp_path / kind / "store.sqlite"
    with ResultsStore(path) as store:
        reqs = requests(tmp_path, FileHasher())
        with make_executor(kind, rs, path, **kw) as ex:
            progress = Engine(store, ex, batch_episodes=10).run(reqs)
        assert progress.done == progress.total == 7 * 24
        return outcomes(store)


@pytest.mark.slow
def test_every_executor_gives_identical_results(tmp_path):
    import ray

    local = run_with("local", tmp_path)
    assert len(local) == 7 * 24
    assert sum(1 for o in local if o[3] is not None) == 7  # the broken env, in every condition
    assert run_with("process", tmp_path, workers=2) == local
    # the cluster's own environment asks for another instruction level: the actors still compute at the driver's
    # (the executor sends its level with each actor and refuses workers at another)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             runtime_env={"env_vars": {"PYTHONPATH": TESTS_DIR + os.pathsep + os.environ.get("PYTHONPATH", ""),
                                       "ATEN_CPU_CAPABILITY": "default"}})
    try:
        assert run_with("ray", tmp_path, workers=2) == local
    finally:
        ray.shutdown()


KILL_SCRIPT = """
import sys
sys.path.insert(0, {tests!r})
from rollout.test_executors import run_audit
run_audit({tmp!r}, {store!r}, step_sleep={sleep})
"""


def run_audit(tmp: str, store_path: str, step_sleep: float = 0.0) -> None:
    """The audit the kill test interrupts: driver and store in one process, commit per episode."""
    rs = RuntimeSpec("rollout.pointmass:build_runtime", {"n_skills": 3, "step_sleep": step_sleep},
                     "rollout.pointmass:apply_delta")
    with ResultsStore(store_path) as store:
        reqs = requests(Path(tmp), FileHasher())
        with make_executor("local", rs, Path(store_path)) as ex:
            Engine(store, ex, batch_episodes=6).run(reqs)


@pytest.mark.slow
def test_kill_9_then_resume_loses_and_duplicates_nothing(tmp_path):
    killed = tmp_path / "killed.sqlite"
    script = KILL_SCRIPT.format(tests=TESTS_DIR, tmp=str(tmp_path), store=str(killed), sleep=0.002)
    proc = subprocess.Popen([sys.executable, "-c", script])
    deadline = time.time() + 120
    n = 0
    while time.time() < deadline and proc.poll() is None:
        if killed.exists():
            try:
                with ResultsStore(killed) as s:
                    n = s.count()
            except Exception:  # noqa: BLE001 - the file may be mid-creation
                n = 0
            if n >= 40:
                break
        time.sleep(0.05)
    assert proc.poll() is None, "the audit finished before it could be killed; raise step_sleep"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    with ResultsStore(killed) as s:
        partial = s.count()
    assert 40 <= partial < 7 * 24
    run_audit(str(tmp_path), str(killed))  # resume
    run_audit(str(tmp_path), str(tmp_path / "clean.sqlite"))  # uninterrupted reference
    with ResultsStore(killed) as a, ResultsStore(tmp_path / "clean.sqlite") as b:
        assert a.count() == b.count() == 7 * 24
        assert outcomes(a) == outcomes(b)


POOL_SCRIPT = """
import sys
sys.path.insert(0, {tests!r})
from pathlib import Path
from rollout.test_executors import requests
from tvaudit.rollout.conditions import FileHasher
from tvaudit.rollout.engine import Engine
from tvaudit.rollout.executors import make_executor
from tvaudit.rollout.runtime import RuntimeSpec
from tvaudit.rollout.store import ResultsStore
rs = RuntimeSpec("rollout.pointmass:build_runtime", {{"n_skills": 3, "step_sleep": 0.01}}, "rollout.pointmass:apply_delta")
with ResultsStore({store!r}) as store, make_executor("process", rs, Path({store!r}), 2) as ex:
    Engine(store, ex, batch_episodes=6).run(requests(Path({tmp!r}), FileHasher()))
"""


def _children(pid: int) -> list[int]:
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads the process table from /proc")
def test_pool_workers_exit_when_their_driver_is_killed(tmp_path):
    store = tmp_path / "store.sqlite"
    proc = subprocess.Popen([sys.executable, "-c", POOL_SCRIPT.format(tests=TESTS_DIR, tmp=str(tmp_path),
                                                                     store=str(store))])
    deadline, workers = time.time() + 120, []
    while time.time() < deadline and proc.poll() is None:
        workers = [c for c in _children(proc.pid) if _children(c) == [] and _alive(c)]
        if store.exists() and len(workers) >= 2:
            with ResultsStore(store) as s:
                if s.count() >= 6:  # the pool is up and rolling out
                    break
        time.sleep(0.05)
    assert proc.poll() is None and len(workers) >= 2, "the pool never started, or the run ended too early"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    gone_by = time.time() + 5
    while time.time() < gone_by and any(_alive(w) for w in workers):
        time.sleep(0.1)
    assert not any(_alive(w) for w in workers), "pool workers outlived their driver"


def test_process_workers_must_be_positive(tmp_path):
    from tvaudit.errors import TvauditError

    spec = RuntimeSpec("rollout.pointmass:build_runtime", {"n_skills": 2})
    with pytest.raises(TvauditError, match="--workers must be >= 1 \\(got 0\\)"):
        make_executor("process", spec, tmp_path / "store.sqlite", workers=0)


@pytest.mark.slow
def test_process_workers_yield_the_cpu_to_the_drivers_training(tmp_path):
    from tvaudit.rollout.executors import ROLLOUT_NICE

    spec = RuntimeSpec("rollout.pointmass:build_runtime", {"n_skills": 2})
    with make_executor("process", spec, tmp_path / "store.sqlite", workers=1) as ex:
        assert ex._pool.submit(os.nice, 0).result() == os.nice(0) + ROLLOUT_NICE > os.nice(0)
