"""train/selfplay.py and rhpc_env.lab.selfplay: RLlib self-play (attacker and defender in turn).

Without ray (the default suite, fast): ``--help``, the argument errors and the missing-ray
message, with ``import ray`` made to fail. With ray (``/tmp/rl/bin/python -m pytest -q
tests/test_selfplay.py`` in a venv with ``pip install -e ".[rllib]"``): multi-agent PPO with two
env runners (separate processes of a local Ray cluster, the env built there from its registered
creator), a phase checkpoint, and ``--resume`` continuing after it with the frozen role's
weights untouched.
"""

import dataclasses
import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent


def load_script():
    spec = importlib.util.spec_from_file_location("train_selfplay", ROOT / "train" /
                                                  "selfplay.py")
    module = sys.modules[spec.name] = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


selfplay = load_script()
from rhpc_env.lab import selfplay as lab  # noqa: E402
from rhpc_env.lab import selfplay_scaling  # noqa: E402
from rhpc_env.lab.training import parse_args  # noqa: E402


@pytest.fixture
def no_ray(monkeypatch):
    """``import ray`` raises ImportError, as where ray is not installed."""
    for name in [m for m in sys.modules if m == "ray" or m.startswith("ray.")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "ray", None)


def exits(argv, code, capsys):
    with pytest.raises(SystemExit) as exc:
        selfplay.main([str(a) for a in argv])
    assert exc.value.code == code
    out = capsys.readouterr()
    assert "Traceback" not in out.err
    return out


# ------------------------------------------------------------------------------------------
# Without ray


def test_help_works_without_ray(no_ray, capsys):
    out = exits(["--help"], 0, capsys).out
    for flag in ("--phases", "--iters-per-phase", "--num-env-runners", "--address", "--resume",
                 "--overwrite", "--measure-scaling"):
        assert flag in out
    assert 'pip install -e ".[rllib]"' in out


def test_yaml_defaults_pass_validation():
    args = parse_args(lab.SelfPlayArgs, lab.SCRIPT, [])
    lab.validate(args)
    assert args == lab.SelfPlayArgs()


BAD = [
    (["--phases", "0"], "must be an integer >= 1, got int 0"),
    (["--iters-per-phase", "-1"], "must be an integer >= 1, got int -1"),
    (["--num-env-runners", "-1"], "must be an integer in [0, 1024], got int -1"),
    (["--train-batch-size", "1"], "must be an integer >= 2, got int 1"),
    (["--minibatch-size", "5000"],
     "must be an integer in [1, --train-batch-size = 4000], got int 5000"),
    (["--num-epochs", "0"], "must be an integer >= 1, got int 0"),
    (["--learning-rate", "0"], "must be a finite number in (0, 1], got float 0.0"),
    (["--gamma", "1.5"], "must be a finite number in (0, 1], got float 1.5"),
    (["--gae-lambda", "1.5"], "must be a finite number in [0, 1], got float 1.5"),
    (["--vf-clip-param", "0"], "must be a finite number > 0, got float 0.0"),
    (["--seed", "-1"], "must be an integer in [0, 2147483647], got int -1"),
    (["--episode-steps", "150"], "must be > 200 (the attacker acts from fdi.start_s"),
    (["--net-arch", "[]"], "must be a non-empty list of layer sizes >= 1, got list []"),
    (["--env", "RHPC-Islanded-Defender-v0"], "must be a PettingZoo id"),
    (["--knowledge", "all"], "must be one of 'links' or 'full', got str 'all'"),
    (["--phi-max", "0"], "must be a finite number > 0, got float 0.0"),
    (["--predictor", "oracle"], "must be one of None, 'hold' or 'lstm', got str 'oracle'"),
    (["--num-cpus", "0"], "must be an integer >= 1 or None, got int 0"),
    (["--scaling-runners", "[0, 2]"],
     "must be a non-empty list of integers >= 1, got list [0, 2]"),
    (["--eval-seeds", "-1"], "must be an integer >= 0, got int -1"),
    (["--run-name", "a/b"], "folder name"), (["--overwrite"], "needs --run-name"),
]


@pytest.mark.parametrize("bad, expected", BAD, ids=[" ".join(b) for b, _ in BAD])
def test_bad_arguments_are_one_line_errors_before_any_work(bad, expected, no_ray, tmp_path,
                                                           capsys):
    err = exits([*bad, "--out", tmp_path / "out"], 2, capsys).err
    last = err.strip().splitlines()[-1]
    assert "error: " in last
    assert bad[0] in last and expected in last, last
    assert not (tmp_path / "out").exists()


def test_missing_ray_is_one_clear_line_and_writes_nothing(no_ray, tmp_path, capsys):
    for extra in ([], ["--measure-scaling", "--scaling-out", tmp_path / "scaling"]):
        err = exits(["--out", tmp_path / "out", *extra], 1, capsys).err
        lines = err.strip().splitlines()
        assert len(lines) == 1, err
        assert "ray[rllib] is not installed" in lines[0]
        assert 'pip install -e ".[rllib]"' in lines[0] and "gymnasium 1.2.2" in lines[0]
    assert not (tmp_path / "out").exists() and not (tmp_path / "scaling").exists()


def fake_run(root, **changes):
    """A run folder as a new run leaves it, without any phase checkpoint."""
    folder = root / "r"
    folder.mkdir(parents=True)
    args = dataclasses.replace(lab.SelfPlayArgs(), out=str(root), run_name="r", **changes)
    (folder / "args.json").write_text(json.dumps(dataclasses.asdict(args)))
    (root / "latest.json").write_text(json.dumps({"run": "r"}))
    return folder


def test_resume_refuses_changed_hyperparameters_and_missing_checkpoints(no_ray, tmp_path,
                                                                        capsys):
    root = tmp_path / "out"
    fake_run(root)
    err = exits(["--resume", "--out", root, "--gamma", "0.5"], 2, capsys).err
    assert "--gamma: run has 0.99, command line has 0.5" in err
    err = exits(["--resume", "--out", root, "--phases", "6"], 2, capsys).err
    assert "no phase checkpoint" in err and "nothing was deleted" in err
    assert sorted(p.name for p in (root / "r").iterdir()) == ["args.json"]


def test_scaling_markdown_and_prediction():
    row = {"env_runners": 1, "env_steps": 3000, "wall_s": 3.0, "env_steps_per_s": 1000.0,
           "per_runner_env_steps_per_s": 1000.0, "env_share": 0.25, "env_us_per_step": 250.0,
           "runner_us_per_step": 1000.0, "pids": [1]}
    split = {"env_runners": 1, "train_batch_size": 2000, "iteration_s": 3.0,
             "sampling_s": 2.0, "learning_s": 1.0}
    pred = selfplay_scaling.predict(1000.0, split)
    assert pred[0]["env_steps_per_s"] == pytest.approx(2000 / 3.0)
    assert pred[-1]["env_runners"] == 64 and pred[-1]["env_steps_per_s"] < 2000  # learner bound
    res = {"env": "RHPC-Islanded-v0", "episode_steps": 1000, "predictor": "lstm", "cores": 2,
           "load_average": [1.0, 1.0, 1.0], "steps_per_runner": 3000, "rows": [row],
           "profile_one_runner": None, "iteration": split, "per_runner_rate": 1000.0,
           "prediction": pred}
    text = selfplay_scaling.scaling_markdown(res)
    assert "| 1 | 1000 | 1000 | 25.0% | 250 | 1000 |" in text and "| 64 |" in text


# ------------------------------------------------------------------------------------------
# With ray (RLlib)

TINY = ["--episode-steps", 300, "--train-batch-size", 600, "--minibatch-size", 150,
        "--num-epochs", 1, "--eval-seeds", 1, "--predictor", "hold", "--threads", 1]


def run_script(*args, timeout=300):
    proc = subprocess.run([sys.executable, str(ROOT / "train" / "selfplay.py"),
                           *map(str, args)], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-5000:]
    return proc.stdout


def test_rllib_two_env_runners_checkpoint_and_resume(tmp_path):
    pytest.importorskip("ray.rllib")
    out = tmp_path / "runs"
    # phase 1: the attacker, 2 iterations, 2 env runners on a local Ray cluster
    text = run_script("--phases", 1, "--iters-per-phase", 2, "--num-env-runners", 2,
                      "--num-cpus", 2, *TINY, "--out", out, "--run-name", "r")
    folder = out / "r"
    assert json.loads((out / "latest.json").read_text()) == {"run": "r"}
    rep = json.loads((folder / "report.json").read_text())
    pids = rep["env_runner_pids"]
    assert len(set(pids)) == 2 and rep["driver_pid"] not in pids  # separate processes
    (phase,) = rep["history"]
    assert phase["trained"] == "attacker" and phase["iterations"] == 2
    assert phase["env_steps"] == 1200 and phase["episodes"] >= 2
    assert all(v is not None for v in phase["mean_episode_reward"].values())
    initial = rep["initial_weights"]
    assert phase["weights"]["defender"] == initial["defender"]  # frozen
    assert phase["weights"]["attacker"] != initial["attacker"]  # trained
    ckpt = folder / "phases" / "phase_001"
    assert (ckpt / "rllib_checkpoint.json").is_file() and (ckpt / "selfplay.json").is_file()
    assert json.loads((folder / "state.json").read_text())["phases_done"] == 1
    assert not list((folder / "phases").glob(".*"))  # no temporary left
    assert len(rep["evaluation"]["matchups"]) == 4
    assert "| 1 | attacker | 2 | 1200 |" in (folder / "report.md").read_text()
    assert "phase 1/1 (attacker) iteration 2/2" in text

    # --resume: phase 2, the defender, from the phase-1 checkpoint with the run's arguments
    text = run_script("--resume", "--phases", 2, "--out", out)
    assert f"resuming from {ckpt}" in text
    rep2 = json.loads((folder / "report.json").read_text())
    first, second = rep2["history"]
    assert first == phase and rep2["initial_weights"] == initial
    assert second["trained"] == "defender" and second["training_iteration"] == 4
    assert second["weights"]["attacker"] == phase["weights"]["attacker"]  # frozen
    assert second["weights"]["defender"] != phase["weights"]["defender"]  # trained
    assert (folder / "phases" / "phase_002" / "rllib_checkpoint.json").is_file()
    assert json.loads((folder / "state.json").read_text())["phases_done"] == 2
    for m in rep2["evaluation"]["matchups"]:
        assert m["defender_reward"] is not None and m["collapsed"] == 0.0


# ------------------------------------------------------------------------------------------
# The final evaluation: rhpc_env.lab.evaluation.evaluate over policy callables (without ray)


def test_final_evaluation_scores_policy_callables_with_evaluate(monkeypatch):
    """The trained policies play through ``evaluate``: a trained defender that always plays
    action 0 scores as the paper's sigma, the matchups without attack have no attacker reward,
    and every row has the report's keys plus evaluate's detection metrics."""
    from rhpc_env.lab import rllib
    from rhpc_env.lab.evaluation import Matchup, evaluate, matchup_core

    args = dataclasses.replace(lab.SelfPlayArgs(), episode_steps=205, eval_seeds=2,
                               predictor="hold")
    opts = lab.make_env_options(**lab.env_options(args))
    spaces = matchup_core(Matchup("islanded", "rhpc", "learned"), 1, opts).action_spaces

    def zeros(algo, role, filters):
        return lambda obs: np.zeros((len(obs), spaces[role].shape[-1]), np.float32)

    monkeypatch.setattr(rllib, "obs_filters", lambda algo: {})
    monkeypatch.setattr(rllib, "deterministic_policy", zeros)
    ev = lab.evaluate_final(None, args)
    assert ev["seeds"] == [400_000, 400_001]
    rows = {(m["attacker"], m["defender"]): m for m in ev["matchups"]}
    assert list(rows) == list(lab.MATCHUPS)
    for row in rows.values():
        assert set(row) == {"attacker", "defender", *lab.REPORT_METRICS}
    for d in ("paper sigma", "trained"):
        assert rows[("none", d)]["attacker_reward"] is None
        assert rows[("trained", d)]["attacker_reward"] is not None
    for a in ("trained", "none"):
        assert {**rows[(a, "trained")], "defender": ""} == {**rows[(a, "paper sigma")],
                                                            "defender": ""}
    direct = evaluate(Matchup("islanded", "rhpc", "none"), ev["seeds"], opts, alarm_counts=True)
    assert rows[("none", "paper sigma")]["defender_reward"] == direct["defender_return"].mean()
    assert rows[("none", "paper sigma")]["false_alarms"] == direct["false_alarms"].mean()
