"""Process hygiene: a killed long command leaves no worker behind; SIGINT/SIGTERM end with one line."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

psutil = pytest.importorskip("psutil")

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux")


# the CLI, with every thread's stack printed on SIGUSR1: a run that does not end says where it waits
_CLI = (
    "import faulthandler as f, signal, sys; f.register(signal.SIGUSR1)\n"
    "from experiments.cli import main; sys.exit(main())"
)


def _as_from_a_shell() -> None:
    """In the child: SIGINT and SIGTERM unblocked, at their default, as a terminal's command starts.
    Seen in CI, rarely: a child of a test worker never saw the SIGINT it was sent (ignored or blocked
    from its start; the worker's own state was clean at every test's start and end)."""
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, signal.SIG_DFL)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, (signal.SIGINT, signal.SIGTERM))


def _popen(cmd: list[str], **kwargs: Any) -> subprocess.Popen:
    return subprocess.Popen(cmd, text=True, preexec_fn=_as_from_a_shell, **kwargs)


def _signal_state(pid: int) -> str:
    try:
        lines = Path(f"/proc/{pid}/status").read_text().splitlines()
    except OSError:
        return "(no /proc status)"
    return " ".join(x for x in lines if x.startswith(("SigPnd", "ShdPnd", "SigBlk", "SigIgn", "SigCgt")))


def _ended(proc: subprocess.Popen, timeout: float) -> str:
    """``proc``'s stderr once it ends; if it has not ended within ``timeout``, its stacks, then fail."""
    try:
        return proc.communicate(timeout=timeout)[1]
    except subprocess.TimeoutExpired:
        state = _signal_state(proc.pid)
        proc.send_signal(signal.SIGUSR1)
        time.sleep(2.0)
        proc.kill()
        pytest.fail(
            f"still running {timeout:.0f} s after the signal ({state}); its threads:\n{proc.communicate()[1]}"
        )


def _start_label(out: Path) -> tuple[subprocess.Popen, list]:
    """A real `dcmotor label` with 2 loky workers, once its workers are busy: (process, descendants)."""
    cmd = [sys.executable, "-c", _CLI, "label", "--n", "400", "--seed", "1", "--out", str(out)]
    cmd += ["--workers", "2", "--shard-size", "5", "--audit", "0", "--no-progress"]
    proc = _popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    parent = psutil.Process(proc.pid)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        kids = parent.children(recursive=True)
        if len(kids) >= 2 and list((out / "shards").glob("shard-*.npz")):
            return proc, kids
        time.sleep(0.2)
    proc.kill()
    pytest.fail("dcmotor label did not start its workers")


def _alive(procs: list) -> list:
    out = []
    for p in procs:
        try:
            if p.is_running() and p.status() != psutil.STATUS_ZOMBIE:
                out.append(p)
        except psutil.NoSuchProcess:
            pass
    return out


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM])
def test_a_killed_label_run_leaves_no_worker_alive(tmp_path: Path, sig: int) -> None:
    proc, kids = _start_label(tmp_path / "d")
    os.kill(proc.pid, sig)
    err = _ended(proc, 30)
    deadline = time.monotonic() + 10
    while _alive(kids) and time.monotonic() < deadline:
        time.sleep(0.2)
    left = _alive(kids)
    for p in left:
        p.kill()
    assert not left, f"orphans after {signal.Signals(sig).name}: {[p.cmdline()[:3] for p in left]}"
    if sig == signal.SIGTERM:
        assert proc.returncode == 143
        lines = err.strip().splitlines()
        assert lines[-1].startswith("dcmotor label: terminated; finished shards are kept in"), err
        assert "Traceback" not in err and "resource_tracker" not in err, err


def test_ctrl_c_prints_one_line_and_keeps_the_finished_shards(tmp_path: Path) -> None:
    out = tmp_path / "d"
    proc, _ = _start_label(out)
    os.kill(proc.pid, signal.SIGINT)
    err = _ended(proc, 30)
    assert proc.returncode == 130 and "Traceback" not in err and "resource_tracker" not in err, err
    assert err.strip().splitlines()[-1] == (
        f"dcmotor label: interrupted; finished shards are kept in {out}; rerun the same command to resume"
    )
    kept = len(list((out / "shards").glob("shard-*.npz")))
    assert kept >= 1


def _label_cmd(out: Path, n: int) -> list[str]:
    return [sys.executable, "-m", "experiments.cli", "label", "--n", str(n), "--seed", "2", "--out", str(out),
            "--workers", "1", "--shard-size", "5", "--audit", "0", "--no-progress"]  # fmt: skip


def test_two_simultaneous_starts_one_writes_the_other_is_told_why(tmp_path: Path) -> None:
    """Two runs started together on a new folder once failed with a misleading 'not empty and has no
    manifest.json', and one's start-up scan deleted the other's in-flight temp shard."""
    for k in range(3):
        out = tmp_path / f"d{k}"
        a, b = (subprocess.Popen(_label_cmd(out, 10), stderr=subprocess.PIPE, text=True) for _ in range(2))
        results = [(p.wait(timeout=120), p.stderr.read()) for p in (a, b)]  # type: ignore[union-attr]
        codes = sorted(rc for rc, _ in results)
        assert codes in ([0, 0], [0, 2]), results
        for rc, err in results:
            if rc == 2:
                want = f"dcmotor label: {out}: another dcmotor process is writing"
                assert err.strip().startswith(want), err
        assert (out / "labels.csv").exists()


def test_a_second_writer_is_refused_before_it_touches_the_folder(tmp_path: Path) -> None:
    out = tmp_path / "d"
    proc, _ = _start_label(out)
    try:
        # an in-flight temp shard of the live run (its name pattern); the second run must not delete it
        tmp = out / "shards" / ".shard-000079.npz.abcd.tmp"
        tmp.write_bytes(b"in flight")
        second = subprocess.run(_label_cmd(out, 400), capture_output=True, text=True, timeout=60)
        assert second.returncode == 2 and "another dcmotor process is writing" in second.stderr
        assert len(second.stderr.strip().splitlines()) == 1 and tmp.exists()
    finally:
        proc.kill()
        proc.wait()


def test_the_resource_tracker_cleans_up_without_printing_after_the_cli() -> None:
    """loky's tracker outlives the parent and warned about every semaphore an interrupt left behind,
    after the CLI's one-line message (seen in CI). `parallel` starts it with those warnings off."""
    code = (
        "from dcmotor_env.procs import parallel; parallel(2)\n"
        "from joblib.externals.loky.backend import resource_tracker as rt\n"
        "rt.ensure_running(); rt.register('/dcmotor-test-leak', 'semlock')\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0 and done.stderr == "", done.stderr


def test_an_interrupt_between_shards_stops_the_pool_at_once_and_silently(tmp_path: Path) -> None:
    """An interrupt that lands in our code (writing a shard) rather than inside joblib's generator left
    that generator to the garbage collector: its 2 workers kept labelling while the CLI's handler held
    the traceback, joblib then warned after the one-line message, and at exit its callback thread
    printed 'cannot schedule new futures after shutdown' tracebacks (the Ctrl-C test's rare hang)."""
    code = (
        "import sys, psutil\n"
        "from agents.dataset import LabelConfig\nfrom experiments import label\n"
        "def stop(k): raise KeyboardInterrupt\n"
        "try:\n"
        f"    label.run({str(tmp_path / 'd')!r}, LabelConfig(n=400, seed=1, shard_size=5), workers=2,"
        " progress=False, on_shard=stop, audit=0)\n"
        "except KeyboardInterrupt as e:\n"
        "    held = e  # as the CLI's handler holds it while it prints\n"
        "    kids = [p for p in psutil.Process().children(recursive=True) if p.status() != 'zombie'\n"
        "            and 'resource_tracker' not in ' '.join(p.cmdline())]\n"
        "    print(len(kids))\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and done.stdout.strip() == "0" and done.stderr == "", (
        done.stdout,
        done.stderr,
    )


@pytest.mark.parametrize(
    ("sig", "code", "word"), [(signal.SIGINT, 130, "interrupted"), (signal.SIGTERM, 143, "terminated")]
)
def test_a_clean_up_that_hangs_after_the_signal_is_ended_with_the_one_line(
    sig: int, code: int, word: str
) -> None:
    """A clean-up that hangs (a pool's abort joins its threads and kills its workers) must not turn
    Ctrl-C into a hang: the watchdog armed by the signal ends the process after its grace period."""
    script = (
        "import time\n"
        "from dcmotor_env.procs import sigterm_as_interrupt\n"
        "words = lambda t: 'cmd: ' + ('terminated' if t else 'interrupted')\n"
        "with sigterm_as_interrupt(words, grace_s=1.0):\n"
        "    try:\n"
        "        print('ready', flush=True); time.sleep(60)\n"
        "    except KeyboardInterrupt:\n"
        "        time.sleep(60)  # the clean-up that hangs\n"
    )
    proc = _popen([sys.executable, "-c", script], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
    t0 = time.monotonic()
    os.kill(proc.pid, sig)
    err = _ended(proc, 20)
    assert proc.returncode == code and err.strip() == f"cmd: {word}", err
    assert time.monotonic() - t0 < 15
