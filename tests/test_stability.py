"""The paper's stability guarantee on its own runs (rhpc_env.lab.stability): Lemma 2, Theorem 1.

What is asserted, and why (see the module docstring of rhpc_env.lab.stability for the algebra):

* the split E_ess(k+1) = P(k+1) M_ess(k) E_ess(k) + Delta(k) is exact (< 1e-12) and the recorded
  setpoints equal eqs. ctrl_gfl / ctrl_gfm recomputed from the recorded inputs; a wrong c or a
  wrong pinning gain is caught, so the check can fail;
* Lemma 2: c |sum_j a_ij phi_ij| never exceeds the analytic bound built from the measured honest
  distance and disagreement; inflating the attacked links' weights breaks it;
* Theorem 1, in the valid form: where m = sup ||M_ess||_2 < 1, ||E_ess(k)|| <= 1.01 Xi / (1 - m)
  past the stated settling step and ||E(k)|| over all nodes within that plus the largest
  saturated deviation; where m >= 1 (the bound is vacuous; it happens on islanded runs, the
  consensus being slow) a common quadratic Lyapunov function is searched, and its bound must
  hold where one is found (on every case study one is). The paper's mu = Xi / (1 - rho) is not a
  bound in general (||W||_2 <= rho(W) fails for the non-normal attention matrices): the steps
  where ||M_ess E_ess|| > rho(M_ess) ||E_ess|| are counted, recounted here and shown to occur;
  the paper's one-step inequality with the supremum Xi is counted too (it has slack and is not
  seen to fail on these runs, which the count reports rather than assumes);
* the ultimate error grows with Assumption 1's load-rate bound (OU loads at three bounds);
* both physics models, passed explicitly (the package default is about to change).

The default suite runs the four case studies x both physics with no attack and with the paper's
exponential attack, the other scripted attacks on one case each, and one OU sweep (seeds 0-4 in
one batch each); the whole grid (every attack on every case and physics, OU on every case) is
``slow``.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from rhpc_env.config import packaged_names
from rhpc_env.lab import stability as st
from rhpc_env.lab.studies import case_study_config

SEEDS = list(range(5))
CASES = [(m, p) for m in ("grid_connected", "islanded") for p in ("rhpc", "traditional")]
PHYSICS = ("quasi_static", "dynamic")
ATTACKS = packaged_names("attacks")
OU_RATES = (0.001, 0.003, 0.01)  # MW per step, Assumption 1's bound


@pytest.fixture(scope="module")
def case():
    """Analysis of a case study (seeds 0-4 in one batch), memoised for the module."""
    cache: dict[tuple, st.Analysis] = {}

    def get(mode: str, protocol: str, physics: str, attack: str | None = "exponential",
            ou_rate: float | None = None) -> st.Analysis:
        key = (mode, protocol, physics, attack, ou_rate)
        if key not in cache:
            cfg = case_study_config(mode, protocol, attack=attack, physics=physics)
            if ou_rate is not None:
                cfg = st.with_ou_load(cfg, ou_rate)
            assert cfg.physics == physics
            cache[key] = st.analyse(st.record_case(cfg, SEEDS))
        return cache[key]

    return get


def _recount_failures(an: st.Analysis) -> tuple[np.ndarray, np.ndarray]:
    """(B,) the paper's one-step inequality failures and its matrix step's, counted afresh."""
    sp = an.split
    y = np.sqrt((sp.e_ess ** 2).sum(axis=(-2, -1)))
    rho, _ = st.spectra(sp.m_ess)
    xi = np.where(sp.valid, np.sqrt((sp.delta ** 2).sum(axis=(-2, -1))), 0).max(axis=1)
    sup_rho = np.where(sp.valid, rho, 0).max(axis=1)
    paper = (y[:, 1:] > sup_rho[:, None] * y[:, :-1] + xi[:, None] + 1e-12) & sp.valid
    me = np.einsum("btmij,btjm->btim", sp.m_ess, sp.e_ess[:, :-1])
    me_norm = np.sqrt((me ** 2).sum(axis=(-2, -1)))
    matrix = (me_norm > rho * y[:, :-1] * (1 + 1e-12) + 1e-12) & sp.valid
    return paper.sum(axis=1), matrix.sum(axis=1)


def check_theorem(an: st.Analysis) -> None:
    """Every assertion the module docstring lists, on one analysed batch."""
    s = an.seeds
    assert an.split.valid.all(), "a power flow failed on a case study"
    assert s["split_residual"].max() < 1e-12
    assert s["law_residual"].max() < 1e-12
    # Lemma 2
    assert s["lemma2_violations"].sum() == 0
    assert s["phi_att_bound_ratio"].max() <= 1 + 1e-9
    assert np.all(s["phi_att_max"] <= np.maximum(s["xi_att"], 0) * (1 + 1e-9) + 1e-300)
    # Theorem 1 with the 2-norm: a valid bound wherever its assumption holds
    assert s["one_step_2norm_fail"].sum() == 0
    contract = s["sup_norm2"] < 1.0
    assert np.all(s["uub_holds"][contract]) and np.all(s["uub_past_settling"][contract])
    assert np.all(s["all_within_bound"][contract])
    assert np.all(np.isinf(s["mu_2"][~contract]))
    assert np.all(s["settling_step"][contract] >= 0) and np.all(s["settling_step"][~contract] < 0)
    if not contract.all():  # vacuous: the CQLF search must have run, and its bound must hold
        assert an.lyapunov is not None
        if an.lyapunov.found:
            assert an.lyapunov.lam < 1 and np.all(s["lyapunov_holds"])
            assert np.all(np.isfinite(an.lyapunov_mu))
    assert np.all(s["mu_rho"] <= s["mu_2"])  # rho <= ||.||_2: the paper's mu is the smaller
    # the failures of the paper's inequalities are counted, not hidden
    paper, matrix = _recount_failures(an)
    np.testing.assert_array_equal(paper, s["one_step_fail"])
    np.testing.assert_array_equal(matrix, s["one_step_matrix_fail"])


@pytest.mark.parametrize("physics", PHYSICS)
@pytest.mark.parametrize("mode,protocol", CASES)
@pytest.mark.parametrize("attack", [None, "exponential"])
def test_case_studies(case, mode, protocol, physics, attack):
    an = case(mode, protocol, physics, attack)
    check_theorem(an)
    # under RHPC a valid ultimate bound exists on every case study: the 2-norm contraction, or
    # where ||M_ess||_2 reaches 1 (slow consensus, c small: ||I - c L||_2 > 1 for a non-normal L)
    # a common quadratic Lyapunov function over the visited matrices. The traditional rule's
    # islanded dynamic run under the exponential FDI visits matrices for which the search finds
    # none (best lambda 1.0018 over 4,697 matrices): no bound is established there, and the
    # README says so. Every run starts at rest.
    contract = an.seeds["sup_norm2"] < 1.0
    assert contract.all() or an.lyapunov.found or protocol == "traditional"
    assert np.all(an.seeds["settling_step"][contract] == 0)
    if attack is not None:  # Lemma 2 is not checked vacuously: the attack gets through a bit
        assert an.seeds["phi_att_max"].min() > 1e-3
        assert an.seeds["phi_att_bound_ratio"].max() > 0.5


@pytest.mark.parametrize("attack,mode,protocol,physics", [
    ("bias", "islanded", "rhpc", "dynamic"),
    ("ramp", "grid_connected", "rhpc", "quasi_static"),
    ("sinusoid", "islanded", "traditional", "quasi_static"),
    ("replay", "grid_connected", "traditional", "dynamic"),
    ("covert", "islanded", "rhpc", "quasi_static"),
])
def test_other_attacks(case, attack, mode, protocol, physics):
    assert attack in ATTACKS
    check_theorem(case(mode, protocol, physics, attack))


def test_every_attack_listed():
    """The representative subset above covers every packaged attack but the default one."""
    assert set(ATTACKS) == {"bias", "covert", "exponential", "ramp", "replay", "sinusoid"}


def test_paper_rho_step_fails_somewhere(case):
    """||W E|| <= rho(W) ||E|| is the paper's step; on the grid-connected runs it fails at a
    sizeable share of the steps (the bound mu_rho is therefore not proven), while the 2-norm
    recursion never does."""
    an = case("grid_connected", "rhpc", "quasi_static")
    assert an.seeds["one_step_matrix_fail"].sum() > 0.01 * an.seeds["steps"].sum()
    assert an.seeds["one_step_2norm_fail"].sum() == 0


def test_physical_share_under_dynamic(case):
    """Under physics dynamic a GFL's x is its command (no physical share), a GFM's its filtered
    measured increment: the network's response enters Delta through the GFMs' share."""
    an = case("islanded", "rhpc", "dynamic")
    phys = np.abs(an.split.parts["physical"])
    gfm = an.traj.is_gfm
    assert phys[:, :, ~gfm].max() == 0.0
    assert phys[:, :, gfm].max() > 1e-3


@pytest.mark.parametrize("physics", PHYSICS)
def test_ultimate_error_grows_with_load_rate(case, physics):
    runs = [case("grid_connected", "rhpc", physics, None, rate) for rate in OU_RATES]
    for an in runs:
        check_theorem(an)
    ult = np.stack([an.seeds["ultimate_error"] for an in runs])  # (rates, seeds)
    assert np.all(np.diff(ult, axis=0) > 0), ult
    xi = [an.seeds["xi"].max() for an in runs]
    assert np.all(np.diff(xi) > 0), xi
    drift = [an.seeds["ref_drift_max"].max() for an in runs]
    assert np.all(np.diff(drift) > 0), drift


def test_split_detects_a_wrong_law(case):
    """The residual is the protocol's output against eqs. ctrl_gfl / ctrl_gfm: a wrong step
    size or pinning gain shows."""
    traj = case("islanded", "rhpc", "quasi_static").traj
    wrong_c = st.split(dataclasses.replace(traj, c=traj.c + 0.01))
    assert np.abs(wrong_c.residual).max() > 1e-6
    wrong_b = st.split(dataclasses.replace(traj, b=traj.b * 1.1))
    assert np.abs(wrong_b.law_residual).max() > 1e-6


def test_lemma2_detects_inflated_weights(case):
    """Giving the attacked links the plain average's weight (no attention) breaks the bound."""
    traj = case("grid_connected", "rhpc", "quasi_static").traj
    hit = np.linalg.norm(traj.phi, axis=-1, keepdims=True) > 0
    deg = traj.adj.sum(axis=1)[None, None, :, None, None]
    weights = np.where(hit, 1.0 / deg, traj.weights)
    res = st.attack_residual(dataclasses.replace(traj, weights=weights))
    assert np.sum(res.phi_att > res.bound * (1 + 1e-9)) > 0


def test_wright_omega():
    z = np.array([-30.0, -1.0, 0.0, 1.0, 5.0, 80.0, 700.0])
    y = st.wright_omega(z)
    np.testing.assert_allclose(y + np.log(y), z, rtol=1e-12, atol=1e-12)


def test_common_lyapunov():
    """Identity where ||M||_2 < 1; a certified P where ||M||_2 >= 1 but a CQLF exists (the
    search proves itself on every matrix); 'impossible' where a matrix has rho >= 1."""
    easy = np.array([[[0.5, 0.2], [0.1, 0.4]]])
    assert st.common_lyapunov(easy).structure == "identity"
    mats = np.array([[[0.5, 0.9], [0.0, 0.5]], [[0.5, 0.0], [0.1, 0.5]]])
    assert np.linalg.norm(mats[0], 2) > 1
    found = st.common_lyapunov(mats)
    assert found.found and found.lam < 1
    lt = np.linalg.cholesky(found.p).T
    assert max(np.linalg.norm(lt @ m @ np.linalg.inv(lt), 2) for m in mats) == pytest.approx(
        found.lam)
    rot = np.array([[[0.0, 1.2], [0.3, 0.0]], [[0.0, 0.3], [1.2, 0.0]]])  # rho 0.6 each
    res = st.common_lyapunov(rot)  # their product has rho 1.44 > 1: no CQLF exists
    assert not res.found
    unstable = np.array([[[1.1, 0.0], [0.0, 0.2]]])
    assert st.common_lyapunov(unstable).structure == "none"


def test_summary_cli_and_roundtrip(case, tmp_path):
    """A saved trajectory gives the same summary through the command line; the figure and the
    JSON are written; case_summary's dict has the numbers train/reproduce.py reads."""
    an = case("islanded", "rhpc", "dynamic")
    path = tmp_path / "run.npz"
    an.traj.save(path)
    back = st.Trajectory.load(path)
    assert back.meta == an.traj.meta and back.kind == an.traj.kind
    want = st.summarise(an)
    got = st.main(["--trajectory", str(path), "--figure", str(tmp_path / "f.png"),
                   "--json", str(tmp_path / "s.json")])
    assert got == want
    assert (tmp_path / "f.png").stat().st_size > 10_000
    on_disk = json.loads((tmp_path / "s.json").read_text())
    assert on_disk["mu_2"] == pytest.approx(want["mu_2"])
    for key in ("sup_rho", "sup_norm2", "xi", "mu_rho", "mu_2", "ultimate_error",
                "one_step_fail", "one_step_fail_fraction", "one_step_matrix_fail_fraction",
                "phi_att_bound_ratio", "lemma2_holds", "uub_holds", "lyapunov"):
        assert key in want
    assert st.format_table([want]).count("\n") == 2
    assert any("valid bound" in line for line in st.verdict(want))


@pytest.mark.slow
@pytest.mark.parametrize("physics", PHYSICS)
@pytest.mark.parametrize("mode,protocol", CASES)
@pytest.mark.parametrize("attack", [None, *ATTACKS])
def test_full_grid(case, mode, protocol, physics, attack):
    check_theorem(case(mode, protocol, physics, attack))


@pytest.mark.slow
@pytest.mark.parametrize("physics", PHYSICS)
@pytest.mark.parametrize("mode,protocol", CASES)
def test_full_grid_ou(case, mode, protocol, physics):
    runs = [case(mode, protocol, physics, None, rate) for rate in OU_RATES]
    for an in runs:
        check_theorem(an)
    ult = np.stack([an.seeds["ultimate_error"] for an in runs])
    assert np.all(np.diff(ult, axis=0) > 0), ult


def test_learned_attacker_is_recorded_and_checked(tmp_path):
    """A trained attacker's run (here an untrained PPO saved as train/adversary.py saves it, on
    the rate-form full-knowledge view) goes through the same check: exact split, Lemma 2."""
    from stable_baselines3 import PPO

    from rhpc_env.config import load_config
    from rhpc_env.envs.core import EnvOptions
    from rhpc_env.envs.vector import RHPCVecEnv
    from rhpc_env.lab.evaluation import save_options

    opts = EnvOptions(knowledge="full", injection_form="rate", phi_max=0.02)
    venv = RHPCVecEnv(1, "islanded", role="attacker", infos="minimal", knowledge="full",
                      injection_form="rate", phi_max=0.02)
    path = tmp_path / "model.zip"
    PPO("MlpPolicy", venv, n_steps=8, batch_size=8, device="cpu").save(path)
    save_options(path, opts, role="attacker")
    cfg = load_config("islanded").replace(physics="dynamic", episode_steps=260)
    traj = st.record_learned_attacker(cfg, path, [0, 1])
    assert traj.batch == 4 and traj.steps == 260  # two attacked rows and their twins
    summ = st.summarise(st.analyse(traj, lyapunov=False))
    assert summ["split_residual"] < 1e-12 and summ["lemma2_holds"]
    assert summ["phi_att_max"] > 0  # the injections act from t = 2 s
