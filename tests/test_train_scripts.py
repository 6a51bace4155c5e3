"""The training scripts end to end with tiny budgets (subprocesses), in their run folders, and
resume after a SIGKILL (tests/test_training_reliability.py checks the other guarantees)."""

import dataclasses
import json
import os
import runpy
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
TINY_PPO = ["--num-envs", "2", "--n-steps", "64", "--batch-size", "64", "--eval-seeds", "1",
            "--threads", "1"]


def run(script, *args, timeout=300):
    proc = subprocess.run([sys.executable, str(ROOT / "train" / script), *map(str, args)],
                          cwd=ROOT, capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc.stdout


def test_adversary_smoke(tmp_path):
    out = tmp_path / "adv"
    text = run("adversary.py", "--total-timesteps", 256, *TINY_PPO, "--out", out,
               "--run-name", "smoke")
    assert json.loads((out / "latest.json").read_text()) == {"run": "smoke"}
    run_dir = out / "smoke"
    rep = json.loads((run_dir / "report.json").read_text())
    assert rep["total_timesteps"] == 256
    assert set(rep["attackers"]) >= {"learned", "bias", "covert", "exponential"}
    assert (run_dir / "model.zip").is_file() and "stealthy" in (run_dir / "report.md").read_text()
    assert json.loads((run_dir / "args.json").read_text())["total_timesteps"] == 256
    assert "strongest scripted" in text


def test_adversary_resume_after_interrupt(tmp_path):
    out = tmp_path / "adv"
    total = 2048
    args = [sys.executable, str(ROOT / "train" / "adversary.py"), "--total-timesteps", total,
            "--checkpoint-every", 256, *TINY_PPO, "--out", out, "--run-name", "r"]
    proc = subprocess.Popen([str(a) for a in args], cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    latest = out / "r" / "checkpoints" / "latest.json"
    deadline = time.time() + 240
    while time.time() < deadline and proc.poll() is None and not latest.is_file():
        time.sleep(0.2)
    assert latest.is_file(), "no checkpoint was written"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    interrupted_at = json.loads(latest.read_text())["steps"]
    assert 0 < interrupted_at < total
    text = run("adversary.py", "--resume", "--out", out)  # the run's saved arguments
    assert f"resuming from {out / 'r' / 'checkpoints'}" in text
    rep = json.loads((out / "r" / "report.json").read_text())
    assert rep["total_timesteps"] == total
    from stable_baselines3 import PPO

    assert PPO.load(out / "r" / "model.zip", device="cpu").num_timesteps == total
    checkpoint = out / "r" / "checkpoints" / json.loads(latest.read_text())["file"]
    assert PPO.load(checkpoint, device="cpu").num_timesteps == total
    assert not list(out.rglob(".*.zip")), "a temporary file was left behind"


def test_defender_smoke(tmp_path):
    out = tmp_path / "def"
    run("defender.py", "--rounds", 1, "--defender-steps", 128, "--attacker-steps", 128,
        "--meta-seeds", 1, "--attacker-eval-seeds", 1, *TINY_PPO, "--out", out,
        "--run-name", "smoke")
    rep = json.loads((out / "smoke" / "report.json").read_text())
    assert set(rep["defenders"]) == {"paper sigma", "RL-tuned"}
    assert "learned:round_1" in rep["defenders"]["RL-tuned"]
    assert rep["selected_round"] == 1 and (out / "smoke" / "selection.json").is_file()
    assert set(rep["comparison"]) == set(rep["defenders"]["RL-tuned"])
    assert json.loads((out / "smoke" / "state.json").read_text())["rounds_done"] == 1
    assert (out / "smoke" / "rounds" / "round_001" / "defender.zip").is_file()


def test_evaluate_smoke(tmp_path):
    out = tmp_path / "eval"
    run("evaluate.py", "--seeds", 1, "--episode-steps", 250, "--modes", '["grid_connected"]',
        "--defenders", '["rhpc", "median"]', "--attackers", '["none", "exponential"]',
        "--out", out)
    rows = (out / "matrix.csv").read_text().splitlines()
    assert len(rows) == 1 + 2 * 2
    assert (out / "matrix.png").stat().st_size > 1000
    assert "median" in (out / "matrix.md").read_text()


def test_reproduce_smoke(tmp_path):
    out = tmp_path / "rep"
    run("reproduce.py", "--seeds", 1, "--out", out)
    claims = json.loads((out / "claims.json").read_text())
    assert {"claim", "mode", "physics", "paper", "ours_rhpc", "ours_traditional",
            "definition"} <= set(claims[0])
    by_physics = {ph: [(r["claim"], r["mode"]) for r in claims if r["physics"] == ph]
                  for ph in ("dynamic", "quasi_static")}
    assert by_physics["dynamic"] == by_physics["quasi_static"] and by_physics["dynamic"]
    # 4 cases x 2 physics, 2 load profiles, 2 dynamics figures, the stability figure
    assert len(list(out.glob("*.png"))) == 13
    assert "dynamic, RHPC" in (out / "claims.md").read_text()
    stab = json.loads((out / "stability.json").read_text())
    assert len(stab) == 8 and all(r["split_residual"] < 1e-12 for r in stab)


def test_bad_argument_is_a_clear_error(tmp_path):
    proc = subprocess.run([sys.executable, str(ROOT / "train" / "adversary.py"), "--env",
                           "RHPC-Nope-v0", "--out", str(tmp_path / "adv")], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert "--env must be an attacker view" in proc.stderr
    assert not (tmp_path / "adv").exists()


@pytest.mark.slow
def test_predictor_training_script_synthetic(tmp_path):
    run("predictor.py", "--synthetic", "--max-minutes", 0.2, "--out", tmp_path / "p.npz")
    assert (tmp_path / "p.npz").is_file() and (tmp_path / "p.json").is_file()


THIN = ("adversary", "defender", "exploit", "evaluate")


@pytest.mark.parametrize("name", THIN)
def test_the_scripts_are_thin_command_lines_over_the_library(name):
    """An Args dataclass of the library and a main that calls it: at most 300 lines, no other
    script run or loaded (no script-calls-script path), no load_script anywhere."""
    import ast

    text = (ROOT / "train" / f"{name}.py").read_text()
    assert len(text.splitlines()) <= 300
    tree = ast.parse(text)
    imported = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    imported |= {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    assert not imported & {"runpy", "importlib", "importlib.util", "subprocess"}
    assert not any(m.startswith("train") for m in imported if m)
    assert "load_script" not in text and "train/adversary.py\", " not in text
    defined = {n.name for n in tree.body if isinstance(n, ast.FunctionDef | ast.ClassDef)}
    assert defined == {"main"}
    namespace = runpy.run_path(str(ROOT / "train" / f"{name}.py"))
    assert dataclasses.is_dataclass(namespace["Args"])
    assert namespace["Args"].__module__.startswith("rhpc_env.lab.training.")


def test_no_load_script_in_the_package():
    import rhpc_env.lab.training as training

    assert not hasattr(training, "load_script")
    for path in (ROOT / "rhpc_env").rglob("*.py"):
        assert "def load_script" not in path.read_text(), path
