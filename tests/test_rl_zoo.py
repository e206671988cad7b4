"""RL Zoo reads the repo's hyperparameter files and trains on DCMotorPID-v0 (as the README documents)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("rl_zoo3")
ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.parametrize("algo", ["ppo", "sac"])
def test_rl_zoo_trains_with_the_repo_conf_file(tmp_path: Path, algo: str) -> None:
    cmd = [sys.executable, "-m", "rl_zoo3.train", "--algo", algo, "--env", "DCMotorPID-v0"]
    cmd += [
        "--gym-packages",
        "dcmotor_env",
        "--conf-file",
        str(ROOT / "agents" / "hyperparams" / f"{algo}.yml"),
    ]
    cmd += ["-n", "300", "-f", str(tmp_path / "logs"), "--eval-freq", "-1", "--seed", "0"]
    cmd += ["--hyperparams", "n_envs:2"] if algo == "ppo" else ["--hyperparams", "learning_starts:100"]
    cmd += ["--env-kwargs", "action_map:'residual'", "action_decades:[1,1,1]"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    assert list((tmp_path / "logs" / algo).glob("DCMotorPID-v0_*/DCMotorPID-v0.zip"))
