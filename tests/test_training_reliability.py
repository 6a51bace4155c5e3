"""Training never loses or silently discards work, and every bad input is a clear error.

The scripts run in-process (``main(argv)``) on tiny budgets; one finished adversary run (a
module fixture) is copied for each test that changes it. The SIGKILL test is in
test_train_scripts.py (it needs a subprocess).
"""

import importlib.util
import json
import shutil
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import DummyVecEnv

from rhpc_env.training import ProgressBar

ROOT = Path(__file__).resolve().parent.parent
TINY_PPO = ["--num-envs", "2", "--n-steps", "64", "--batch-size", "64", "--eval-seeds", "1",
            "--threads", "1"]
FINISHED_STEPS = 512  # 4 rollouts of 128; checkpoints kept at 384 and 512


def script(name):
    """``train/<name>.py`` as a module (its ``main(argv)`` runs the script in-process)."""
    spec = importlib.util.spec_from_file_location(f"train_{name}", ROOT / "train" / f"{name}.py")
    module = sys.modules[spec.name] = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


adversary, defender, evaluate = script("adversary"), script("defender"), script("evaluate")


def run(module, *argv):
    return module.main([str(a) for a in argv])


@pytest.fixture(scope="module", autouse=True)
def keep_torch_threads():
    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """The root of one finished adversary run, made as the README's Quickstart makes it."""
    root = tmp_path_factory.mktemp("finished") / "adv"
    run(adversary, "--total-timesteps", FINISHED_STEPS, "--checkpoint-every", 128, *TINY_PPO,
        "--out", root)
    return root


def run_folder(root):
    return root / json.loads((root / "latest.json").read_text())["run"]


def copy_of(finished, tmp_path):
    root = tmp_path / "adv"
    shutil.copytree(finished, root)
    return root, run_folder(root)


def snapshot(root):
    """Every file under ``root`` with its size and modification time."""
    return {p: (p.stat().st_size, p.stat().st_mtime_ns) for p in root.rglob("*") if p.is_file()}


def truncate(path):
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def refused(module, argv, capsys):
    """Run a script that must refuse: exit status 2, no traceback; returns its stderr."""
    with pytest.raises(SystemExit) as exc:
        run(module, *argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return err


BAD_ADVERSARY = [
    ("--total-timesteps", "-5"), ("--num-envs", "0"), ("--num-envs", "100000"),
    ("--n-steps", "0"), ("--n-epochs", "0"),
    ("--batch-size", "1"), ("--batch-size", "100"), ("--batch-size", "256"), ("--gamma", "2"),
    ("--gamma", "-1"), ("--gamma", "0"), ("--gamma", "nan"), ("--gae-lambda", "1.5"),
    ("--learning-rate", "0"), ("--learning-rate", "inf"), ("--ent-coef", "-0.1"),
    ("--checkpoint-every", "0"), ("--eval-seeds", "0"), ("--threads", "0"), ("--seed", "-1"),
    ("--log-std-init", "1e6"), ("--net-arch", "[]"), ("--net-arch", "[0]"),
    ("--phi-max", "0"), ("--knowledge", "everything"), ("--lambda-alarm", "-1"),
    ("--energy-cost", "-1"), ("--env", "RHPC-Islanded-Defender-v0"), ("--run-name", "a/b"),
    ("--overwrite",), ("--resume", "--overwrite"), ("--defender", "nope"),
    ("--defender", "rhpc-tuned"), ("--defender-model", "no/such/defender.zip"),
    ("--injection-form", "ramp"), ("--alarm-budget", "2"),
]
BAD_DEFENDER = [
    ("--rounds", "0"), ("--num-envs", "5000"), ("--defender-steps", "-1"),
    ("--attacker-steps", "0"),
    ("--batch-size", "256"), ("--gamma", "1.5"), ("--env", "RHPC-Islanded-v0"),
    ("--sigma-max", "0"), ("--eval-seeds", "0"), ("--net-arch", "[64, -1]"),
    ("--policy", "mlp"), ("--attacker-models", '{"a": "no/such/model.zip"}'),
    ("--num-envs", "1"), ("--gae-lambda", "2"),
]
BAD_EVALUATE = [
    ("--seeds", "0"), ("--seed-start", "-1"), ("--modes", "[]"), ("--modes", '["mars"]'),
    ("--defenders", '["nope"]'), ("--attackers", '["zap"]'), ("--episode-steps", "0"),
    ("--phi-max", "-1"), ("--attacker-models", '{"ppo": "no/such/model.zip"}'),
]


TINY = {"adversary": ["--total-timesteps", "128", *TINY_PPO],
        "defender": ["--rounds", "1", "--defender-steps", "128", "--attacker-steps", "128",
                     "--meta-seeds", "1", "--attacker-eval-seeds", "1", *TINY_PPO],
        "evaluate": ["--seeds", "1", "--episode-steps", "10", "--modes", '["islanded"]',
                     "--defenders", '["rhpc"]', "--attackers", '["none"]']}


@pytest.mark.parametrize("name, bad", [
    pytest.param(name, bad, id=f"{name} {' '.join(bad)}")
    for name, cases in (("adversary", BAD_ADVERSARY), ("defender", BAD_DEFENDER),
                        ("evaluate", BAD_EVALUATE))
    for bad in cases])
def test_bad_arguments_are_refused_before_any_work(name, bad, finished, tmp_path, capsys):
    module = {"adversary": adversary, "defender": defender, "evaluate": evaluate}[name]
    root = finished if name == "adversary" else tmp_path / "out"
    before = snapshot(finished)
    tiny = TINY[name]  # were a bad value accepted, the run would stay short
    err = refused(module, [*tiny, *bad, "--out", root], capsys)
    last = err.strip().splitlines()[-1]
    assert "error: " in last and bad[0] in last
    assert snapshot(finished) == before
    assert not (tmp_path / "out").exists()


def test_yaml_defaults_pass_validation():
    for module, name in ((adversary, "adversary"), (defender, "defender"),
                         (evaluate, "evaluate")):
        args = module.parse_args(module.Args, name, [])
        module.validate(args)
        assert args == module.Args()


def test_negative_timesteps_after_a_finished_run_leave_it_untouched(finished, capsys):
    folder = run_folder(finished)
    model, report = (folder / "model.zip").read_bytes(), (folder / "report.json").read_bytes()
    err = refused(adversary, ["--total-timesteps", -5, "--out", finished], capsys)
    assert "--total-timesteps must be >= 1" in err
    assert (folder / "model.zip").read_bytes() == model
    assert (folder / "report.json").read_bytes() == report
    assert {p.name for p in finished.iterdir()} == {"latest.json", folder.name}


def test_two_runs_into_one_out_keep_both(finished, tmp_path):
    root, first = copy_of(finished, tmp_path)
    before = snapshot(first)
    run(adversary, "--total-timesteps", 256, *TINY_PPO, "--out", root)
    second = run_folder(root)
    assert second != first and snapshot(first) == before
    for folder, steps in ((first, FINISHED_STEPS), (second, 256)):
        assert (folder / "model.zip").is_file() and (folder / "report.md").is_file()
        assert json.loads((folder / "report.json").read_text())["total_timesteps"] == steps
        assert (folder / "checkpoints" / f"ckpt_{steps:09d}.zip").is_file()
    assert sorted(p.name for p in (first / "checkpoints").glob("*.zip")) == [
        "ckpt_000000384.zip", "ckpt_000000512.zip"]


def test_existing_run_folder_needs_overwrite_or_resume(finished, tmp_path, capsys):
    root, folder = copy_of(finished, tmp_path)
    before = snapshot(root)
    err = refused(adversary, ["--run-name", folder.name, "--out", root], capsys)
    assert "--overwrite" in err and "--resume" in err
    assert snapshot(root) == before
    run(adversary, "--run-name", folder.name, "--overwrite", "--total-timesteps", 128,
        *TINY_PPO, "--out", root)
    assert json.loads((folder / "report.json").read_text())["total_timesteps"] == 128
    assert sorted(p.name for p in (folder / "checkpoints").glob("*.zip")) == [
        "ckpt_000000128.zip"]


def test_resume_with_changed_hyperparameters_is_refused(finished, capsys):
    before = snapshot(finished)
    err = refused(adversary, ["--resume", "--gamma", "0.99", "--n-steps", "32", "--out",
                                   finished], capsys)
    assert "--gamma: run has 0.999, command line has 0.99" in err
    assert "--n-steps: run has 64, command line has 32" in err
    assert snapshot(finished) == before


def test_resume_skips_a_truncated_checkpoint_and_says_so(finished, tmp_path, capsys):
    root, folder = copy_of(finished, tmp_path)
    ckpts = folder / "checkpoints"
    truncate(ckpts / "ckpt_000000512.zip")
    run(adversary, "--resume", "--out", root)
    out = capsys.readouterr().out
    assert f"resuming from {ckpts / 'ckpt_000000384.zip'}; skipped newer: ckpt_000000512.zip" \
        in out
    assert PPO.load(ckpts / "ckpt_000000384.zip", device="cpu").num_timesteps == 384
    assert PPO.load(ckpts / "ckpt_000000512.zip", device="cpu").num_timesteps == 512
    assert json.loads((folder / "report.json").read_text())["total_timesteps"] == FINISHED_STEPS


def test_resume_with_a_truncated_vecnormalize_falls_back(finished, tmp_path, capsys):
    root, folder = copy_of(finished, tmp_path)
    ckpts = folder / "checkpoints"
    truncate(ckpts / "ckpt_000000512.vecnormalize.pkl")
    files = set(snapshot(root))
    run(adversary, "--resume", "--out", root)
    out = capsys.readouterr().out
    assert f"resuming from {ckpts / 'ckpt_000000384.zip'}; skipped newer: ckpt_000000512" in out
    assert "UnpicklingError" in out or "EOFError" in out
    assert files <= set(snapshot(root)), "a file was deleted"


def test_resume_recovers_from_truncated_latest_json(finished, tmp_path, capsys):
    root, folder = copy_of(finished, tmp_path)
    truncate(root / "latest.json")
    truncate(folder / "checkpoints" / "latest.json")
    run(adversary, "--resume", "--out", root)
    out = capsys.readouterr().out
    assert f"taking the run started last, {folder.name}" in out
    assert "checkpoints/latest.json is unreadable" in out
    assert f"resuming from {folder / 'checkpoints' / 'ckpt_000000512.zip'}" in out
    assert "nothing to train" in out
    assert json.loads((root / "latest.json").read_text()) == {"run": folder.name}


def test_resume_when_no_checkpoint_loads_refuses_and_deletes_nothing(finished, tmp_path,
                                                                     capsys):
    root, folder = copy_of(finished, tmp_path)
    for ckpt in (folder / "checkpoints").glob("*.zip"):
        truncate(ckpt)
    before = snapshot(root)
    err = refused(adversary, ["--resume", "--out", root], capsys)
    assert "no checkpoint" in err and "ckpt_000000384.zip" in err and "nothing was deleted" in err
    assert snapshot(root) == before


def test_defender_resumes_after_round_one_with_a_truncated_state_json(tmp_path, capsys):
    root = tmp_path / "def"
    run(defender, "--rounds", 1, "--defender-steps", 128, "--attacker-steps", 128,
        "--meta-seeds", 1, "--attacker-eval-seeds", 1, *TINY_PPO, "--out", root)
    folder = run_folder(root)
    truncate(folder / "state.json")
    round_1 = snapshot(folder / "rounds")
    capsys.readouterr()
    run(defender, "--resume", "--rounds", 2, "--out", root)
    out = capsys.readouterr().out
    assert "state.json is unreadable" in out and "resuming after round 1" in out
    state = json.loads((folder / "state.json").read_text())
    assert state["rounds_done"] == 2 and state["defender_steps"] == 256
    assert snapshot(folder / "rounds").items() >= round_1.items()
    truncate(folder / "rounds" / "round_002" / "attacker" / "model.zip")
    run(defender, "--resume", "--out", root)
    out = capsys.readouterr().out
    assert "skipped newer: round_002" in out and "resuming after round 1" in out
    assert "redoing round 2" in out  # the round is redone whole: its attacker faces its defender
    attacker = PPO.load(folder / "rounds" / "round_002" / "attacker" / "model.zip")
    assert attacker.num_timesteps == 128  # a fresh best response per round


class SlowFirstStep(gym.Env):
    """A trivial env whose first step takes ``delay`` s (as numba's first compile does)."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (1,))
    action_space = gym.spaces.Box(-1.0, 1.0, (1,))

    def __init__(self, delay=0.0):
        self.delay, self.first_step_end = delay, None

    def reset(self, seed=None, options=None):
        return np.zeros(1, dtype=np.float32), {}

    def step(self, action):
        if self.first_step_end is None:
            time.sleep(self.delay)
            self.first_step_end = time.time()
        return np.zeros(1, dtype=np.float32), 0.0, False, False, {}


def tiny_ppo(delay=0.0):
    env = DummyVecEnv([lambda: SlowFirstStep(delay)] * 2)
    return PPO("MlpPolicy", env, n_steps=32, batch_size=64, n_epochs=1, device="cpu",
               policy_kwargs={"net_arch": [8]})


def test_progress_bar_total_is_the_steps_sb3_runs():
    model = tiny_ppo()
    for target, initial, total in ((100, 0, 128), (64, 128, 192)):  # whole rollouts of 64
        bar = ProgressBar()
        model.learn(total_timesteps=target, reset_num_timesteps=False, callback=bar)
        assert bar.bar.initial == initial
        assert bar.bar.n == bar.bar.total == total == model.num_timesteps


def test_progress_bar_clock_starts_after_the_first_env_step():
    model = tiny_ppo(delay=0.5)
    bar = ProgressBar()
    model.learn(total_timesteps=64, callback=bar)
    assert bar.bar.start_t >= model.env.envs[0].first_step_end
