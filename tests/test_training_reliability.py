"""Training never loses or silently discards work, and every bad input is a clear error.

The scripts run in-process (``main(argv)``, or ``run_script`` where the exit status and the
one-line message matter) on tiny budgets; one finished adversary run (a module fixture) is
copied for each test that changes it. Signals and a second process holding a run folder need
subprocesses (the SIGKILL resume test is in test_train_scripts.py).
"""

import dataclasses
import errno
import fcntl
import json
import os
import re
import runpy
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import DummyVecEnv

from rhpc_env.lab.training import ProgressBar, parse_args, run_script
from rhpc_env.lab.training.best_response import AdversaryArgs
from rhpc_env.lab.training.best_response import validate as validate_adversary
from rhpc_env.lab.training.exploitability import ExploitArgs
from rhpc_env.lab.training.exploitability import validate as validate_exploit
from rhpc_env.lab.training.matrix import MatrixArgs
from rhpc_env.lab.training.matrix import validate as validate_matrix
from rhpc_env.lab.training.population import DefenderArgs
from rhpc_env.lab.training.population import validate as validate_defender

ROOT = Path(__file__).resolve().parent.parent
TINY_PPO = ["--num-envs", "2", "--n-steps", "64", "--batch-size", "64", "--eval-seeds", "1",
            "--threads", "1"]
FINISHED_STEPS = 512  # 4 rollouts of 128; checkpoints kept at 384 and 512


def main_of(name):
    """The ``main(argv)`` of the command line ``train/<name>.py`` (run in-process)."""
    return runpy.run_path(str(ROOT / "train" / f"{name}.py"))["main"]


adversary, defender, evaluate = main_of("adversary"), main_of("defender"), main_of("evaluate")
exploit = main_of("exploit")


def run(main, *argv):
    return main([str(a) for a in argv])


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


def refused(main, argv, capsys):
    """Run a script that must refuse: exit status 2, no traceback; returns its stderr."""
    with pytest.raises(SystemExit) as exc:
        run(main, *argv)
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
    ("--phi-max", "1e300"), ("--lambda-alarm", "1e300"), ("--energy-cost", "inf"),
    ("--eval-seeds", "5000"), ("--eval-seed-start", "2147483647", "--eval-seeds", "2"),
    ("--threads", "100000"), ("--n-steps", "10_000_000"), ("--total-timesteps", "1.5"),
]
BAD_DEFENDER = [
    ("--rounds", "0"), ("--num-envs", "5000"), ("--defender-steps", "-1"),
    ("--attacker-steps", "0"),
    ("--batch-size", "256"), ("--gamma", "1.5"), ("--env", "RHPC-Islanded-v0"),
    ("--sigma-max", "0"), ("--eval-seeds", "0"), ("--net-arch", "[64, -1]"),
    ("--policy", "mlp"), ("--attacker-models", '{"a": "no/such/model.zip"}'),
    ("--num-envs", "1"), ("--gae-lambda", "2"),
    ("--sigma-max", "1e300"), ("--meta-gain", "1e300"), ("--meta-seeds", "5000"),
    ("--attacker-eval-seeds", "5000"), ("--seed", "2147483000"), ("--threads", "5000"),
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
    main = {"adversary": adversary, "defender": defender, "evaluate": evaluate}[name]
    root = finished if name == "adversary" else tmp_path / "out"
    before = snapshot(finished)
    tiny = TINY[name]  # were a bad value accepted, the run would stay short
    err = refused(main, [*tiny, *bad, "--out", root], capsys)
    last = err.strip().splitlines()[-1]
    assert "error: " in last and bad[0] in last
    assert snapshot(finished) == before
    assert not (tmp_path / "out").exists()


ARGS = [(AdversaryArgs, validate_adversary), (DefenderArgs, validate_defender),
        (MatrixArgs, validate_matrix), (ExploitArgs, validate_exploit)]


@pytest.mark.parametrize("cls, validate", ARGS, ids=[c.CONFIG for c, _ in ARGS])
def test_yaml_defaults_pass_validation(cls, validate):
    args = parse_args(cls, cls.CONFIG, [])
    validate(args)
    assert args == cls()


@pytest.mark.parametrize("cls", [c for c, _ in ARGS], ids=[c.CONFIG for c, _ in ARGS])
def test_the_yaml_and_the_args_agree_key_for_key(cls):
    """The packaged YAML is the one source of every default: each key a field, each field a
    key, in the same order, the dataclass's default that very value."""
    from rhpc_env.config import read_yaml, resolve_path

    values = read_yaml(resolve_path(cls.CONFIG, subdir="train"))
    fields = dataclasses.fields(cls)
    assert list(values) == [f.name for f in fields]
    defaults = dataclasses.asdict(cls())
    for name, value in values.items():
        assert defaults[name] == (tuple(value) if isinstance(value, list) else value), name


def test_a_yaml_that_disagrees_with_its_args_stops_the_import(tmp_path):
    from rhpc_env.config.fields import Int, ranged
    from rhpc_env.lab.training import yaml_defaults

    path = tmp_path / "tiny.yaml"
    path.write_text("steps: 3\nextra: 1\n")

    def declare():
        @dataclasses.dataclass(frozen=True)
        @yaml_defaults(str(path))
        class Tiny:
            steps: int = ranged(rule=Int(1))
            seed: int = ranged()

    with pytest.raises(TypeError, match=r"keys \['extra', 'seed'\] are in only one of them"):
        declare()
    path.write_text("steps: 3\nseed: 7\n")

    @dataclasses.dataclass(frozen=True)
    @yaml_defaults(str(path))
    class Tiny:
        steps: int = ranged(rule=Int(1))
        seed: int = ranged()

    assert Tiny() == Tiny(steps=3, seed=7)
    assert dataclasses.fields(Tiny)[0].metadata["rule"] == Int(1)


def test_negative_timesteps_after_a_finished_run_leave_it_untouched(finished, capsys):
    folder = run_folder(finished)
    model, report = (folder / "model.zip").read_bytes(), (folder / "report.json").read_bytes()
    err = refused(adversary, ["--total-timesteps", -5, "--out", finished], capsys)
    assert "--total-timesteps must be an integer >= 1, got int -5" in err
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


@pytest.mark.slow  # ~140 s; .ci/run runs it after the default suite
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


# --------------------------------------------------------------------------------------------
# Run folders: the marker, the lock


def last_line(err):
    return err.strip().splitlines()[-1]


def test_overwrite_replaces_only_a_run_of_the_same_script(tmp_path, capsys):
    root = tmp_path / "v"
    (root / "d").mkdir(parents=True)
    (root / "d" / "keep").touch()
    err = refused(adversary, [*TINY["adversary"], "--out", root, "--run-name", "d",
                              "--overwrite"], capsys)
    assert f"run folder {root / 'd'} holds files but no run (no .rhpc-run.json)" in last_line(err)
    (root / "old").mkdir()
    (root / "old" / "args.json").write_text("{}")  # args.json alone is not a marker
    err = refused(adversary, [*TINY["adversary"], "--out", root, "--run-name", "old",
                              "--overwrite"], capsys)
    assert "holds a run without its .rhpc-run.json" in last_line(err)
    (root / "def").mkdir()
    (root / "def" / ".rhpc-run.json").write_text('{"script": "defender"}')
    for flags in (["--overwrite"], []):
        err = refused(adversary, [*TINY["adversary"], "--out", root, "--run-name", "def",
                                  *flags], capsys)
        assert "holds a run of train/defender.py" in last_line(err)
    err = refused(adversary, ["--out", root, "--run-name", "def", "--resume"], capsys)
    assert "it holds a run of train/defender.py, not of train/adversary.py" in last_line(err)
    assert (root / "d" / "keep").is_file() and not (root / "latest.json").exists()
    (root / "d" / "keep").unlink()  # an empty folder is fine to use
    run(adversary, *TINY["adversary"], "--out", root, "--run-name", "d")
    assert json.loads((root / "d" / ".rhpc-run.json").read_text()) == {"script": "adversary"}
    assert json.loads((root / "latest.json").read_text()) == {"run": "d"}


def wait_for(path, proc, timeout=240):
    deadline = time.time() + timeout
    while time.time() < deadline and proc.poll() is None and not path.is_file():
        time.sleep(0.2)
    assert path.is_file(), f"{path} was not written (exit status {proc.poll()})"


def start_adversary(root, *argv, stderr=subprocess.DEVNULL):
    args = [sys.executable, ROOT / "train" / "adversary.py", *TINY_PPO, "--out", root, *argv]
    return subprocess.Popen([str(a) for a in args], cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=stderr)


def test_a_running_run_holds_its_folder_until_it_dies(tmp_path, capsys):
    root = tmp_path / "adv"
    root.mkdir()
    (root / "r").mkdir()
    fd = os.open(root / "r" / ".rhpc-run.lock", os.O_RDONLY | os.O_CREAT)
    fcntl.flock(fd, fcntl.LOCK_EX)  # a run starting in r, before it wrote anything
    try:
        err = refused(adversary, [*TINY["adversary"], "--out", root, "--run-name", "r"], capsys)
    finally:
        os.close(fd)
    assert (f"run folder {root / 'r'} is in use by process {os.getpid()}"
            in last_line(err))
    assert {p.relative_to(root) for p in root.rglob("*")} == {Path("r"), Path("r/.rhpc-run.lock")}

    proc = start_adversary(root, "--total-timesteps", 100_000, "--run-name", "r")
    try:
        wait_for(root / "r" / "args.json", proc)
        for argv in (["--run-name", "r", "--overwrite", *TINY["adversary"]],
                     ["--run-name", "r", "--resume"], ["--resume"]):
            err = refused(adversary, [*argv, "--out", root], capsys)
            assert (f"run folder {root / 'r'} is in use by process {proc.pid}"
                    in last_line(err)), err
    finally:
        proc.kill()  # SIGKILL: the kernel drops its lock
        proc.wait()
    run(adversary, "--run-name", "r", "--overwrite", *TINY["adversary"], "--out", root)
    assert json.loads((root / "r" / "report.json").read_text())["total_timesteps"] == 128


# --------------------------------------------------------------------------------------------
# Interrupts


ON_STEP = ProgressBar._on_step


def interrupt_at(monkeypatch, desc, steps):
    """Ctrl-C (a KeyboardInterrupt) once the progress bar ``desc`` passes ``steps``."""

    def stop(self):
        if self.desc == desc and self.model.num_timesteps >= steps:
            raise KeyboardInterrupt
        return ON_STEP(self)

    monkeypatch.setattr(ProgressBar, "_on_step", stop)


def test_an_interrupt_checkpoints_the_steps_learned_and_resume_continues(tmp_path, monkeypatch,
                                                                       capsys):
    root = tmp_path / "adv"
    interrupt_at(monkeypatch, "attacker", 3 * 128 + 10)  # in the 4th rollout, no checkpoint yet
    assert run_script(adversary, [str(a) for a in [
        "--total-timesteps", 1024, "--checkpoint-every", 10**6, *TINY_PPO, "--out", root,
        "--run-name", "r"]]) == 130
    err = capsys.readouterr().err
    ckpt = root / "r" / "checkpoints" / "ckpt_000000384.zip"
    assert "Traceback" not in err
    assert last_line(err).endswith(f": interrupted at 384 steps; checkpoint written to {ckpt}; "
                                   f"continue with --resume")
    assert PPO.load(ckpt, device="cpu").num_timesteps == 384  # the rollout cut short: dropped
    monkeypatch.undo()
    run(adversary, "--resume", "--total-timesteps", 512, "--out", root)
    assert f"resuming from {ckpt}" in capsys.readouterr().out
    assert json.loads((root / "r" / "report.json").read_text())["total_timesteps"] == 512


@pytest.mark.parametrize("sig, status", [(signal.SIGINT, 130), (signal.SIGTERM, 143)],
                         ids=["SIGINT", "SIGTERM"])
def test_a_signal_writes_a_checkpoint_and_one_line(sig, status, tmp_path, capsys):
    root, log = tmp_path / "adv", tmp_path / "stderr"
    latest = root / "r" / "checkpoints" / "latest.json"
    with open(log, "w") as stderr:
        proc = start_adversary(root, "--total-timesteps", 100_000, "--checkpoint-every", 256,
                               "--run-name", "r", stderr=stderr)
        try:
            wait_for(latest, proc)
            time.sleep(1.5)
            before = json.loads(latest.read_text())["steps"]
            proc.send_signal(sig)
            assert proc.wait(timeout=120) == status
        finally:
            proc.kill()
    err = log.read_text()
    assert "Traceback" not in err
    m = re.fullmatch(r"adversary\.py: interrupted at ([\d,]+) steps; checkpoint written to "
                     r"(\S+); continue with --resume", last_line(err))
    assert m, err[-2000:]
    steps = int(m[1].replace(",", ""))
    ckpt = root / "r" / "checkpoints" / f"ckpt_{steps:09d}.zip"
    assert steps >= before >= 256 and m[2] == str(ckpt)  # nothing learned before it is lost
    assert json.loads(latest.read_text()) == {"file": ckpt.name, "steps": steps}
    assert PPO.load(ckpt, device="cpu").num_timesteps == steps
    if sig == signal.SIGINT:
        run(adversary, "--resume", "--total-timesteps", steps + 128, "--out", root)
        assert f"resuming from {root / 'r' / 'checkpoints'}" in capsys.readouterr().out
        rep = json.loads((root / "r" / "report.json").read_text())
        assert rep["total_timesteps"] == steps + 128


@pytest.mark.slow  # ~30 s; .ci/run runs it after the default suite
def test_defender_continues_an_interrupted_round_in_its_phase(tmp_path, monkeypatch, capsys):
    root = tmp_path / "def"
    here = root / "d" / "rounds" / "round_001"
    argv = [str(a) for a in ["--rounds", 1, "--defender-steps", 256, "--attacker-steps", 256,
                             "--meta-seeds", 1, "--attacker-eval-seeds", 1, *TINY_PPO, "--out",
                             root, "--run-name", "d"]]
    interrupt_at(monkeypatch, "round 1 defender", 128 + 4)
    assert run_script(defender, argv) == 130
    ckpt = here / "checkpoints" / "ckpt_000000128.zip"
    assert last_line(capsys.readouterr().err).endswith(
        f": interrupted in round 1's defender phase at 128 steps; checkpoint written to {ckpt}; "
        f"continue with --resume")
    assert json.loads((here / "interrupted.json").read_text())["phase"] == "defender"

    interrupt_at(monkeypatch, "attacker", 128 + 4)
    assert run_script(defender, ["--resume", "--out", str(root)]) == 130
    out, err = capsys.readouterr()
    assert "continuing round 1 in its defender phase" in out
    ckpt = here / "attacker" / "checkpoints" / "ckpt_000000128.zip"
    assert last_line(err).endswith(
        f": round 1's attacker phase: interrupted at 128 steps; checkpoint written to {ckpt}; "
        f"continue with --resume")
    assert PPO.load(here / "defender.zip", device="cpu").num_timesteps == 256

    monkeypatch.undo()
    run(defender, "--resume", "--out", root)
    out = capsys.readouterr().out
    assert "continuing round 1 in its attacker phase" in out and f"resuming from {ckpt}" in out
    state = json.loads((root / "d" / "state.json").read_text())
    assert (state["rounds_done"], state["defender_steps"], state["attacker_steps"]) == (
        1, 256, 256)
    assert not (here / "interrupted.json").exists()


# --------------------------------------------------------------------------------------------
# Output folders and write errors


EXPLOIT_TINY = ["--defenders", '["median"]', "--seeds", "[0]", "--total-timesteps", "128",
                "--eval-seeds", "1", "--report-seeds", "1", "--adversary-flags",
                json.dumps(["--num-envs", "2", "--n-steps", "64", "--batch-size", "64"])]


@pytest.mark.parametrize("name", ["adversary", "defender", "exploit"])
def test_an_out_that_cannot_be_written_is_refused_before_any_work(name, tmp_path, capsys):
    main = {"adversary": adversary, "defender": defender, "exploit": exploit}[name]
    blocker = tmp_path / "file"
    blocker.write_text("")
    out = blocker / "runs"
    err = refused(main, [*TINY.get(name, EXPLOIT_TINY), "--out", out], capsys)
    assert f"error: --out: cannot write into {out} (Not a directory)" in last_line(err)


def test_a_full_disk_is_one_line_naming_the_file(tmp_path, monkeypatch, capsys):
    def no_space(self, path, *args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(PPO, "save", no_space)
    root = tmp_path / "adv"
    assert run_script(adversary, [*TINY["adversary"], "--out", str(root),
                                       "--run-name", "r"]) == 1
    err = capsys.readouterr().err
    ckpt = root / "r" / "checkpoints" / "ckpt_000000128.zip"
    assert "Traceback" not in err
    assert last_line(err).endswith(f": error: cannot write {ckpt}: No space left on device")
    assert not list(root.rglob(".*.zip")), "a temporary file was left behind"


# --------------------------------------------------------------------------------------------
# Arguments


def test_int_flags_take_scientific_notation_and_underscores(capsys):
    args = parse_args(AdversaryArgs, "adversary", [
        "--total-timesteps", "1e6", "--checkpoint-every", "25_000", "--eval-seed-start", "2.5e5"])
    assert (args.total_timesteps, args.checkpoint_every, args.eval_seed_start) == (
        1_000_000, 25_000, 250_000)
    assert type(args.total_timesteps) is int
    for bad in ("1.5", "1e-3", "1__0"):
        with pytest.raises(SystemExit) as exc:
            parse_args(AdversaryArgs, "adversary", ["--total-timesteps", bad])
        assert exc.value.code == 2
        assert "argument --total-timesteps: must be an integer" in last_line(
            capsys.readouterr().err)


@pytest.mark.parametrize("phi_max", ["1e300", "1e7"])
def test_a_refused_env_option_leaves_no_folder_and_latest_json_unchanged(phi_max, finished,
                                                                        tmp_path, capsys):
    fresh = tmp_path / "fresh"
    err = refused(adversary, [*TINY["adversary"], "--phi-max", phi_max, "--out", fresh], capsys)
    assert "error: --phi-max must be" in last_line(err)
    assert not fresh.exists()
    root, _ = copy_of(finished, tmp_path)
    before = snapshot(root)
    for name in ([], ["--run-name", "new"]):
        refused(adversary, [*TINY["adversary"], "--phi-max", phi_max, *name, "--out", root],
                capsys)
    assert snapshot(root) == before


def model_copy(finished, folder, *, drop=(), role=None, data=None):
    """A copy of the finished run's attacker (``model.zip`` and its sidecars) in ``folder``,
    without the sidecars ``drop``, with its recorded ``role`` or zip bytes replaced."""
    source = run_folder(finished)
    folder.mkdir(parents=True)
    for name in ("model.zip", "model.env.json", "model.obs_norm.npz"):
        if name not in drop:
            shutil.copy(source / name, folder / name)
    if role is not None:
        options = json.loads((folder / "model.env.json").read_text())
        (folder / "model.env.json").write_text(json.dumps({**options, "role": role}))
    if data is not None:
        (folder / "model.zip").write_bytes(data(folder / "model.zip"))
    return folder / "model.zip"


def test_model_arguments_are_dry_checked_before_any_work(finished, tmp_path, capsys):
    attacker = run_folder(finished) / "model.zip"
    cases = {
        "not a zip": (model_copy(finished, tmp_path / "junk", data=lambda p: b"no model"),
                      "is not an SB3 model that loads"),
        "truncated": (model_copy(finished, tmp_path / "torn",
                                 data=lambda p: p.read_bytes()[:1000]),
                      "is not an SB3 model that loads"),
        "no normalizer": (model_copy(finished, tmp_path / "nonorm", drop=["model.obs_norm.npz"]),
                          "has no model.obs_norm.npz beside it"),
        "no options": (model_copy(finished, tmp_path / "noopts", drop=["model.env.json"]),
                       "has no model.env.json beside it"),
        "a defender": (model_copy(finished, tmp_path / "role", role="defender"),
                       "is a trained defender model; it cannot play the attacker"),
    }
    out = tmp_path / "out"
    for path, message in cases.values():
        err = refused(defender, [*TINY["defender"], "--attacker-models",
                                 json.dumps({"a": str(path)}), "--out", out], capsys)
        assert "--attacker-models: 'a': " in last_line(err) and message in last_line(err), err
    for main, argv in ((exploit, [*EXPLOIT_TINY, "--defender-models",
                                    json.dumps({"t": str(attacker)})]),
                         (adversary, [*TINY["adversary"], "--defender", "rhpc-tuned",
                                      "--defender-model", attacker])):
        err = refused(main, [*argv, "--out", out], capsys)
        assert "is a trained attacker model" in last_line(err), err
    assert not out.exists()
