"""The package as a user installs it: a wheel, in a fresh virtual environment, outside the checkout.

``test_packaged_configs_*`` and ``test_list_attacks_*`` are unit checks of the packaged data.
``test_wheel_install`` (marker ``wheel``, ~35 s on 2 cores, mostly numba compiling in the new
venv; ``-m wheel`` runs it alone, ``-m 'not wheel'`` skips it) builds the wheel from a copy of the
tracked and untracked-but-not-ignored files (so it never writes into the checkout), installs it
with ``--no-deps`` into a new venv that then sees this interpreter's site-packages through a
``.pth`` file (no download; a ``.pth`` only appends those folders to ``sys.path``, so the editable
install's finder there never runs), and runs a script from a temporary folder, without
PYTHONPATH, that makes every registered env and steps it.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import site
import subprocess
import sys
import sysconfig
import textwrap
import venv
from importlib import resources
from pathlib import Path

import pytest

import rhpc_env.config
from rhpc_env.config import ConfigError, config_dir
from rhpc_env.cyber import attacks

CHECKOUT = Path(__file__).resolve().parent.parent
CHECKOUT_CONFIGS = CHECKOUT / "configs"
SOURCE_DIRS = ("rhpc_env", "agents", "configs")
COPY_IGNORE = (".git", ".venv", ".ci-venv", "build", "dist", "*.egg-info", "__pycache__", "runs")


def _checkout_yaml() -> list[str]:
    """Every YAML file under the checkout's ``configs/``, relative, sorted."""
    files = CHECKOUT_CONFIGS.rglob("*.yaml")
    return sorted(p.relative_to(CHECKOUT_CONFIGS).as_posix() for p in files)


def _checkout_attacks() -> list[str]:
    return sorted(p.stem for p in (CHECKOUT_CONFIGS / "attacks").glob("*.yaml"))


# --------------------------------------------------------------------------------------------
# Unit checks of the packaged data.


def test_packaged_configs_are_a_regular_package() -> None:
    """``rhpc_env.configs`` resolves to a real folder (a namespace package gives a
    MultiplexedPath, which a wheel install turned into the string ``MultiplexedPath(...)``)."""
    for name in ("rhpc_env.configs", "rhpc_env.configs.attacks", "rhpc_env.configs.train"):
        folder = resources.files(name)
        assert isinstance(folder, Path) and folder.is_dir(), (name, folder)
    folder = config_dir()
    assert isinstance(folder, Path) and folder.is_dir()
    assert (folder / "islanded.yaml").is_file() and (folder / "grid_connected.yaml").is_file()
    assert folder.resolve() == Path(str(resources.files("rhpc_env.configs"))).resolve()


def test_list_attacks_is_the_packaged_suite() -> None:
    assert attacks.list_attacks() == _checkout_attacks() != []


def test_list_attacks_refuses_an_empty_suite(monkeypatch: pytest.MonkeyPatch,
                                              tmp_path: Path) -> None:
    """No packaged attack is a broken install, not an empty suite run silently attack-free."""
    monkeypatch.setattr(rhpc_env.config.files, "config_dir", lambda: tmp_path)
    monkeypatch.setattr(attacks, "config_dir", lambda: tmp_path)
    with pytest.raises(ConfigError, match="no packaged attacks"):
        attacks.list_attacks()


# --------------------------------------------------------------------------------------------
# The wheel in a fresh virtual environment.

CHECK_SCRIPT = textwrap.dedent(
    """
    import json, subprocess, sys
    from pathlib import Path

    import gymnasium

    import agents
    import rhpc_env
    from rhpc_env.config import config_dir
    from rhpc_env.control.predictor import DEFAULT_WEIGHTS
    from rhpc_env.cyber.attacks import list_attacks
    from rhpc_env.envs.registration import GYM_IDS

    out = {"prefix": sys.prefix, "rhpc_env": rhpc_env.__file__, "agents": agents.__file__,
           "configs": str(config_dir()), "weights": str(DEFAULT_WEIGHTS),
           "weights_found": DEFAULT_WEIGHTS.is_file(), "attacks": list_attacks(),
           "yaml": sorted(p.relative_to(config_dir()).as_posix()
                          for p in config_dir().rglob("*.yaml")),
           "rewards": {}, "suites": {}}
    for env_id in GYM_IDS:
        env = gymnasium.make(env_id)
        env.reset(seed=0)
        env.action_space.seed(0)
        rewards = [env.step(env.action_space.sample())[1] for _ in range(3)]
        out["rewards"][env_id] = rewards
        out["suites"][env_id] = list(env.unwrapped.core.attack_names)
        env.close()
    # The defender's attack suite with the scenario given as a YAML path (the issue's case).
    env = gymnasium.make("RHPC-Islanded-Defender-v0", config=str(config_dir() / "islanded.yaml"))
    out["suites"]["path"] = list(env.unwrapped.core.attack_names)
    for mode in ("islanded", "grid_connected"):
        par = rhpc_env.parallel_env(mode)
        par.reset(seed=0)
        for agent in par.agents:
            par.action_space(agent).seed(0)
        for _ in range(3):
            _, rew, _, _, _ = par.step({a: par.action_space(a).sample() for a in par.agents})
        out["rewards"][mode] = [float(v) for v in rew.values()]
        out["policies_" + mode] = sorted(agents.scripted_policies(par, seed=0))
    site = Path(rhpc_env.__file__).parent.parent
    out["sources"] = sorted(p.relative_to(site).as_posix() for pkg in ("rhpc_env", "agents")
                            for p in (site / pkg).rglob("*.py"))
    out["modules"] = sorted(
        str(getattr(m, "__file__", None)) for name, m in list(sys.modules.items())
        if name.split(".")[0] in ("rhpc_env", "agents") and getattr(m, "__file__", None)
    )
    bench = subprocess.run([sys.executable, "-m", "rhpc_env.lab.bench", "env", "--help"],
                           capture_output=True, text=True)
    out["bench_rc"], out["bench_err"] = bench.returncode, bench.stderr[-2000:]
    print("RESULT " + json.dumps(out))
    """
)


def _source_files() -> list[str]:
    """The checkout's tracked and untracked-but-not-ignored files ([] outside a git clone)."""
    if shutil.which("git") is None or not (CHECKOUT / ".git").exists():
        return []
    listed = subprocess.run(
        ["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
        cwd=CHECKOUT, capture_output=True, check=True,
    ).stdout.decode().split("\0")
    return [name for name in listed if name and (CHECKOUT / name).is_file()]


def copy_source(dest: Path) -> Path:
    """A copy of the source tree at ``dest`` (git's file list; without git, a filtered copy)."""
    files = _source_files()
    if not files:
        shutil.copytree(CHECKOUT, dest, ignore=shutil.ignore_patterns(*COPY_IGNORE))
        return dest
    for name in files:
        target = dest / name
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(CHECKOUT / name, target)
    return dest


def build_wheel(source: Path, out: Path) -> Path:
    """``pip wheel`` of ``source`` into ``out`` (no isolation: this environment's setuptools)."""
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation",
         "-w", str(out), str(source)],
        cwd=source, check=True,
    )
    (wheel,) = out.glob("rhpc_env-*.whl")
    return wheel


def venv_python(root: Path) -> Path:
    return root / ("Scripts/python.exe" if os.name == "nt" else "bin/python")


def clean_env(root: Path) -> dict[str, str]:
    """This process's environment without PYTHONPATH/PYTHONHOME, the venv ``root`` active."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    env["VIRTUAL_ENV"] = str(root)
    env["PYTHONNOUSERSITE"] = "1"
    env["PATH"] = os.pathsep.join([str(venv_python(root).parent), env.get("PATH", "")])
    return env


def dependency_dirs() -> list[str]:
    """This interpreter's site-packages folders (the installed third-party dependencies)."""
    dirs = list(site.getsitepackages())
    if site.ENABLE_USER_SITE:
        dirs.append(site.getusersitepackages())
    return [d for d in dict.fromkeys(dirs) if Path(d).is_dir()]


def make_venv(root: Path, wheel: Path) -> Path:
    """A fresh venv with ``wheel`` installed (no deps), then this interpreter's dependencies.

    The wheel goes in first, while the venv sees nothing else (so pip neither finds the
    checkout's editable rhpc-env nor touches it); the ``.pth`` file written afterwards appends
    the dependency folders to ``sys.path`` behind the venv's own site-packages. Lines of a
    ``.pth`` are added as plain path entries: the ``.pth`` files inside those folders (the
    editable install's finder) are not run.
    """
    venv.EnvBuilder(with_pip=False, symlinks=os.name != "nt").create(root)
    python = venv_python(root)
    subprocess.run(
        [sys.executable, "-m", "pip", "--python", str(python), "install", "-q", "--no-deps",
         "--no-index", str(wheel)],
        env=clean_env(root), check=True,
    )
    purelib = subprocess.run(
        [str(python), "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"],
        env=clean_env(root), capture_output=True, text=True, check=True,
    ).stdout.strip()
    assert Path(purelib).resolve() != Path(sysconfig.get_path("purelib")).resolve()
    (Path(purelib) / "_rhpc_test_dependencies.pth").write_text("\n".join(dependency_dirs()) + "\n")
    return python


def expected_sources(src: Path) -> list[str]:
    """The ``.py`` files a wheel of ``src`` must install (``configs/`` is ``rhpc_env.configs``)."""
    names = [p.relative_to(src).as_posix() for pkg in ("rhpc_env", "agents")
             for p in (src / pkg).rglob("*.py")]
    names += [f"rhpc_env/configs/{p.relative_to(src / 'configs').as_posix()}"
              for p in (src / "configs").rglob("*.py")]
    return sorted(names)


def _inside(path: str, folder: str) -> bool:
    return Path(path).resolve().is_relative_to(Path(folder).resolve())


@pytest.mark.wheel
def test_wheel_install(tmp_path: Path) -> None:
    """Every env, the attack suite, the agents and the bench CLI work from an installed wheel."""
    src = copy_source(tmp_path / "src")
    sources = expected_sources(src)
    wheel = build_wheel(src, tmp_path / "dist")
    python = make_venv(tmp_path / "venv", wheel)
    work = tmp_path / "work"
    work.mkdir()
    script = work / "check.py"
    script.write_text(CHECK_SCRIPT)
    proc = subprocess.run([str(python), str(script)], cwd=work, env=clean_env(tmp_path / "venv"),
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-4000:]
    (line,) = [x for x in proc.stdout.splitlines() if x.startswith("RESULT ")]
    out = json.loads(line.removeprefix("RESULT "))

    prefix = out["prefix"]
    assert _inside(prefix, str(tmp_path / "venv"))
    for key in ("rhpc_env", "agents", "configs", "weights"):
        assert _inside(out[key], prefix), (key, out[key])
        assert not any(_inside(out[key], str(CHECKOUT / d)) for d in SOURCE_DIRS), (key, out[key])
    assert all(_inside(m, prefix) for m in out["modules"]), out["modules"]
    assert out["sources"] == sources  # every module made it into the wheel's package list
    assert out["weights_found"]
    assert out["yaml"] == _checkout_yaml()
    assert out["attacks"] == _checkout_attacks() != []
    for env_id, suite in out["suites"].items():
        if "Defender" in env_id or env_id == "path":
            assert suite == out["attacks"], (env_id, suite)
    for mode in ("islanded", "grid_connected"):
        assert out["policies_" + mode] == out["attacks"]
    assert all(all(map(math.isfinite, r)) for r in out["rewards"].values()), out["rewards"]
    assert out["bench_rc"] == 0, out["bench_err"]
