"""train/evaluate.py checks every input before the first cell and keeps the cells it computed.

Each refusal is one line on stderr with exit status 2 and leaves no output folder behind; the
models are tiny PPOs (an untrained 4-unit net) saved with their sidecar files through the
training scripts' own helpers; the cells run one seed of short episodes.
"""

import json
import runpy
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from rhpc_env.lab.evaluation import options_path
from rhpc_env.lab.training import matrix

ROOT = Path(__file__).resolve().parent.parent
ATTACK_STEPS = "205"  # the attack starts at t = 2 s, step 200: five attacked steps
BASE = ["--seeds", "1", "--modes", '["islanded"]', "--defenders", '["rhpc"]']


evaluate_main = runpy.run_path(str(ROOT / "train" / "evaluate.py"))["main"]
"""The command line ``train/evaluate.py``, run in-process."""


@pytest.fixture(scope="module", autouse=True)
def keep_torch_threads():
    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)


def tiny_model(path: Path, role: str) -> Path:
    """An untrained PPO of ``role`` behind VecNormalize, saved as the training scripts save."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecNormalize

    from rhpc_env.envs.core import EnvOptions
    from rhpc_env.envs.vector import RHPCVecEnv
    from rhpc_env.lab.evaluation import save_options
    from rhpc_env.lab.training import atomic_save_model, atomic_save_normalization

    venv = VecNormalize(RHPCVecEnv(1, "islanded", role=role, infos="minimal"))
    model = PPO("MlpPolicy", venv, n_steps=8, batch_size=8, device="cpu",
                policy_kwargs={"net_arch": [4]})
    atomic_save_model(model, path)
    atomic_save_normalization(venv, path)
    save_options(path, EnvOptions(), role=role)
    return path


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    folder = tmp_path_factory.mktemp("models")
    return {role: tiny_model(folder / f"{role}.zip", role) for role in ("attacker", "defender")}


def copy_model(model: Path, folder: Path, leave_out: str | None = None) -> Path:
    """``model`` and its sidecar files (``<stem>.*``) copied into ``folder``, but
    ``leave_out`` (a suffix such as ``.env.json``)."""
    folder.mkdir(exist_ok=True)
    for file in model.parent.glob(f"{model.stem}.*"):
        if leave_out is None or not file.name.endswith(leave_out):
            shutil.copy(file, folder / file.name)
    return folder / model.name


def refused(argv, capsys) -> str:
    """The one-line error of a command line refused with status 2 before any cell ran."""
    with pytest.raises(SystemExit) as exc:
        evaluate_main([str(a) for a in argv])
    assert exc.value.code == 2
    out, err = capsys.readouterr()
    assert "reward" not in out, "a cell ran before the refusal"
    assert err.count("\n") == 1 and "Traceback" not in err
    return err


@pytest.mark.parametrize("recorded", [True, False], ids=["role recorded", "role not recorded"])
def test_model_of_the_wrong_role_is_refused_before_any_cell(models, recorded, tmp_path, capsys):
    model = copy_model(models["defender"], tmp_path / "m")
    if not recorded:  # an options file written before roles were recorded
        options = json.loads(options_path(model).read_text())
        del options["role"]
        options_path(model).write_text(json.dumps(options))
    err = refused([*BASE, "--episode-steps", ATTACK_STEPS, "--attackers", '["none"]',
                   "--attacker-models", json.dumps({"x": str(model)}),
                   "--out", tmp_path / "out"], capsys)
    assert "--attacker-models: 'x': " in err
    want = ("is a trained defender model, not an attacker" if recorded else
            "this model expects an observation of 161 values (role not recorded); this env "
            "gives 72 (attacker, knowledge=links)")
    assert want in err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("missing", [".env.json", ".obs_norm.npz"])
def test_model_without_a_sidecar_file_is_refused(models, missing, tmp_path, capsys):
    model = copy_model(models["attacker"], tmp_path / "m", leave_out=missing)
    err = refused([*BASE, "--episode-steps", ATTACK_STEPS, "--attackers", '["none"]',
                   "--attacker-models", json.dumps({"x": str(model)}),
                   "--out", tmp_path / "out"], capsys)
    assert f"--attacker-models: 'x': {model} has no attacker{missing} beside it" in err
    assert not (tmp_path / "out").exists()


def test_file_that_is_not_a_zip_is_refused(models, tmp_path, capsys):
    model = copy_model(models["defender"], tmp_path / "m")
    model.write_text("not a model\n")
    err = refused([*BASE, "--episode-steps", "10", "--attackers", '["none"]',
                   "--defender-models", json.dumps({"d": str(model)}),
                   "--out", tmp_path / "out"], capsys)
    assert f"--defender-models: 'd': {model} is not an SB3 model that loads (BadZipFile" in err


@pytest.mark.parametrize("attackers", ["scripted", "learned"])
def test_episode_that_ends_before_the_attack_is_refused(models, attackers, tmp_path, capsys):
    argv = [*BASE, "--episode-steps", "100", "--out", tmp_path / "out"]
    if attackers == "scripted":
        argv += ["--attackers", '["none", "bias"]']
    else:
        argv += ["--attackers", '["none"]',
                 "--attacker-models", json.dumps({"x": str(models["attacker"])})]
    err = refused(argv, capsys)
    assert "--episode-steps 100 ends before the attack starts in the islanded mode " \
           "(fdi.start_s = 2 s, step 200)" in err
    assert "use --episode-steps > 200" in err


@pytest.mark.parametrize("where", ["under a file", "in /proc"])
def test_unwritable_out_is_refused_before_any_cell(where, tmp_path, capsys):
    (tmp_path / "file").write_text("")
    out = tmp_path / "file" / "matrix" if where == "under a file" else Path("/proc/rhpc-eval")
    err = refused([*BASE, "--episode-steps", "10", "--attackers", '["none"]', "--out", out],
                  capsys)
    assert f"--out: cannot write into {out}" in err


def fake_evaluate(calls, fail_at=None):
    """A stand-in for rhpc_env.lab.evaluation.evaluate that counts its cells and fails at the
    ``fail_at``-th (1-based)."""

    def run(matchup, seeds, options, episode_steps):
        calls.append(matchup.attacker)
        if len(calls) == fail_at:
            raise RuntimeError("this cell fails")
        n = len(seeds)
        base = float(len(matchup.attacker))
        return {"defender_return": np.full(n, -base), "damage": np.full(n, base / 100),
                "alarm_rate": np.zeros(n), "collapsed": np.zeros(n, dtype=bool)}

    return run


def test_finished_cells_survive_a_failing_cell_and_a_rerun_keeps_them(tmp_path, monkeypatch,
                                                                       capsys):
    out = tmp_path / "out"
    argv = [*BASE, "--episode-steps", "250", "--attackers", '["none", "bias", "ramp"]',
            "--out", str(out)]
    calls = []
    monkeypatch.setattr(matrix, "evaluate", fake_evaluate(calls, fail_at=2))
    with pytest.raises(RuntimeError, match="this cell fails"):
        evaluate_main(argv)
    header, *rows = (out / "matrix.csv").read_text().splitlines()
    assert header.split(",") == matrix.COLUMNS
    assert [r.split(",")[:3] for r in rows] == [["islanded", "rhpc", "none"]]
    assert len(json.loads((out / "matrix.json").read_text())["cells"]) == 1
    first = rows[0]

    # the same command again runs only the cells not yet done, and finishes the matrix
    calls.clear()
    monkeypatch.setattr(matrix, "evaluate", fake_evaluate(calls))
    assert evaluate_main(argv) == 0
    assert calls == ["bias", "ramp"]
    assert "(kept from matrix.json)" in capsys.readouterr().out
    _, *rows = (out / "matrix.csv").read_text().splitlines()
    assert len(rows) == 3 and rows[0] == first
    assert "| rhpc |" in (out / "matrix.md").read_text() and (out / "matrix.png").is_file()

    # other settings (here the seeds) make every cell run again
    calls.clear()
    assert evaluate_main([*argv, "--seeds", "2"]) == 0
    assert calls == ["none", "bias", "ramp"]


def test_valid_models_pass_the_checks_and_play(models, tmp_path):
    out = tmp_path / "out"
    assert evaluate_main([*BASE, "--episode-steps", ATTACK_STEPS, "--attackers", '["none"]',
                          "--attacker-models", json.dumps({"a": str(models["attacker"])}),
                          "--defender-models", json.dumps({"d": str(models["defender"])}),
                          "--out", str(out)]) == 0
    _, *rows = (out / "matrix.csv").read_text().splitlines()
    cells = [r.split(",")[:3] for r in rows]
    assert cells == [["islanded", d, a] for d in ("rhpc", "rhpc-tuned:d")
                     for a in ("none", "learned:a")]
