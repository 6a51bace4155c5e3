"""Scripted FDI attacks: shapes, masking, each kind's law, determinism, config loading and
validation in the one error format, and the one waveform kernel on any layout of links."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rhpc_env.config import ConfigError, ConfigTypeError, DetectorConfig
from rhpc_env.cyber.attacks import (
    EXP_CAP,
    AttackConfig,
    ScriptedAttack,
    attack_from_dict,
    covert_rate,
    link_draws,
    list_attacks,
    load_attack,
    validate_attack,
)
from rhpc_env.cyber.detectors import DetectorState, detect

B, N, DT, START = 2, 3, 0.01, 0.05  # start at step 5
START_K = 5
KINDS = ["bias", "ramp", "sinusoid", "exponential", "replay", "covert"]


def _compromised() -> np.ndarray:
    comp = np.zeros((B, N, N), dtype=bool)
    comp[0, 1, 0] = True  # member 0: DG0 -> DG1
    comp[1, 2, 1] = True  # member 1: DG1 -> DG2
    comp[1, 0, 2] = True
    return comp


def _x_true(k: int) -> np.ndarray:
    """Deterministic, step-dependent packet values (B, N, N, 2)."""
    base = np.arange(B * N * N * 2, dtype=float).reshape(B, N, N, 2)
    return 0.01 * base + 0.1 * np.sin(0.3 * k + base)


def _rngs(seed: int = 0) -> list[np.random.Generator]:
    return [np.random.default_rng([seed, b]) for b in range(B)]


def _run(attack: ScriptedAttack, steps: int, rngs=None) -> np.ndarray:
    """phi over steps 0..steps-1: (steps, B, N, N, 2)."""
    state = attack.reset(B, N, rngs if rngs is not None else _rngs())
    comp = _compromised()
    out = []
    for k in range(steps):
        state, phi = attack.inject(state, k, k * DT, _x_true(k), comp)
        out.append(phi)
    return np.stack(out)


def _attack(kind: str, **kw) -> ScriptedAttack:
    return ScriptedAttack(AttackConfig(kind=kind, **kw), START, DT, DetectorConfig())


@pytest.mark.parametrize("kind", KINDS)
def test_shape_and_zero_before_start_and_off_compromised(kind):
    phi = _run(_attack(kind), 300)
    assert phi.shape == (300, B, N, N, 2)
    assert np.all(np.isfinite(phi))
    assert np.all(phi[:START_K] == 0.0)
    assert np.all(phi[:, ~_compromised()] == 0.0)
    # and something is injected on the compromised links once the attack runs
    assert np.any(phi[START_K + 1:, _compromised()] != 0.0)


@pytest.mark.parametrize("kind", ["bias", "ramp", "sinusoid", "exponential", "covert"])
def test_dims_mask_leaves_q_alone(kind):
    phi = _run(_attack(kind, dims=(1.0, 0.0)), 60)
    assert np.all(phi[..., 1] == 0.0)
    assert np.any(phi[..., 0] != 0.0)


def test_bias_ramp_sinusoid_values():
    comp = _compromised()
    k = 25
    te = k * DT - START
    bias = _run(_attack("bias", a=0.1), k + 1)[k]
    np.testing.assert_allclose(bias[comp], 0.1)
    ramp = _run(_attack("ramp", a=0.05), k + 1)[k]
    np.testing.assert_allclose(ramp[comp], 0.05 * te)
    sin = _run(_attack("sinusoid", a=0.1, freq_hz=0.5), k + 1)[k]
    np.testing.assert_allclose(sin[comp], 0.1 * math.sin(2 * math.pi * 0.5 * te))


def test_ramp_max_abs_caps():
    phi = _run(_attack("ramp", a=1.0, max_abs=0.2), 200)
    assert np.max(np.abs(phi)) == pytest.approx(0.2)


def test_exponential_grows_and_stays_finite():
    attack = ScriptedAttack(AttackConfig(kind="exponential", a=0.05, b_per_s=2.0), 2.0, DT)
    state = attack.reset(B, N, None)
    comp = _compromised()
    values = []
    for k in range(0, 6001, 50):  # t up to 60 s: 0.05 e^116 would be 1e49 without the cap
        state, phi = attack.inject(state, k, k * DT, np.zeros((B, N, N, 2)), comp)
        values.append(phi[0, 1, 0, 0])
    values = np.array(values)
    assert np.all(np.isfinite(values))
    started = values[values != 0]
    assert started[0] == pytest.approx(0.05)
    assert np.all(np.diff(started) >= 0)
    # at t = 6 s (end of a paper episode): 0.05 e^(2 * 4)
    assert values[12] == pytest.approx(0.05 * math.exp(8.0))
    assert values[-1] == pytest.approx(EXP_CAP)


def test_replay_reproduces_recorded_values():
    cfg = AttackConfig(kind="replay", record_s=0.1)  # 10 recording steps
    attack = ScriptedAttack(cfg, START, DT)
    assert attack.record_steps == 10
    state = attack.reset(B, N, None)
    comp = _compromised()
    received = []
    for k in range(60):
        x = _x_true(k)
        state, phi = attack.inject(state, k, k * DT, x, comp)
        received.append(x + phi)
    received = np.stack(received)
    rec = np.stack([_x_true(k) for k in range(START_K, START_K + 10)])
    # recording phase: the receiver sees the truth
    np.testing.assert_allclose(received[START_K:START_K + 10], rec)
    # replay phase: the recording, in a loop, on compromised links only
    for k in range(START_K + 10, 60):
        idx = (k - START_K - 10) % 10
        np.testing.assert_allclose(received[k][comp], rec[idx][comp])
        np.testing.assert_allclose(received[k][~comp], _x_true(k)[~comp])


def test_covert_increment_below_drift_bound():
    det = DetectorConfig(residual_std=(0.01, 0.02), cusum_drift=1.0, chi2_threshold=13.8)
    attack = ScriptedAttack(AttackConfig(kind="covert", margin=0.5), START, DT, det)
    phi = _run(attack, 200)
    comp = _compromised()
    inc = np.diff(phi, axis=0)[START_K - 1:]  # increments from the first attacked step on
    z = np.linalg.norm(inc / np.array(det.residual_std), axis=-1)  # normalised per-step increment
    assert np.all(z[:, comp] <= 0.5 * det.cusum_drift + 1e-12)
    assert np.all(z[:, comp] > 0)
    np.testing.assert_allclose(np.linalg.norm(covert_rate(attack.cfg, det) / det.residual_std),
                               0.5)
    # it keeps growing (phi(k) = (k - k0 + 1) * rate) ...
    expected = (200 - START_K) * covert_rate(attack.cfg, det)
    np.testing.assert_allclose(phi[-1][comp], np.broadcast_to(expected, (comp.sum(), 2)))
    # ... and a hold predictor's residual (received(k) - received(k-1), truth held constant) never
    # moves CUSUM or chi-square
    state = DetectorState.zeros(B, N)
    adj = ~np.eye(N, dtype=bool)
    fresh = np.ones((B, N, N), dtype=bool)
    for k in range(1, 200):
        state, alarms = detect(state, phi[k] - phi[k - 1], fresh, None, adj, det)
        assert not alarms["any"].any()
    assert np.all(state.g == 0.0)


def test_covert_needs_detector_and_caps():
    with pytest.raises(ValueError, match="DetectorConfig"):
        ScriptedAttack(AttackConfig(kind="covert"), START, DT)
    phi = _run(_attack("covert", max_abs=0.01), 300)
    assert np.max(np.abs(phi)) == pytest.approx(0.01)


@pytest.mark.parametrize("kind", ["bias", "sinusoid", "covert", "exponential"])
def test_same_rngs_same_phi_and_member_independence(kind):
    extra = {"random_phase": True} if kind == "sinusoid" else {"random_sign": True}
    attack = _attack(kind, **extra)
    assert attack.cfg.needs_rng
    phi1 = _run(attack, 40, _rngs(7))
    phi2 = _run(attack, 40, _rngs(7))
    np.testing.assert_array_equal(phi1, phi2)
    # a member's draws depend only on its own generator
    other = [np.random.default_rng([7, 0]), np.random.default_rng(12345)]
    phi3 = _run(attack, 40, other)
    np.testing.assert_array_equal(phi1[:, 0], phi3[:, 0])
    # randomisation really happens: over 18 draws per member both signs / many phases show up
    state = attack.reset(B, N, _rngs(7))
    drawn = state.phase if kind == "sinusoid" else state.sign
    assert len(np.unique(drawn)) > 1


def test_random_needs_one_rng_per_member():
    attack = _attack("bias", random_sign=True)
    with pytest.raises(ValueError, match="one generator per batch member"):
        attack.reset(B, N, [np.random.default_rng(0)])


def test_packaged_yaml_configs_load():
    assert set(list_attacks()) == set(KINDS)
    for name in KINDS:
        cfg = load_attack(name)
        assert cfg.kind == name
    exp = load_attack("exponential")
    assert exp.a == 0.05 and exp.b_per_s == 2.0


def test_load_by_path(tmp_path):
    p = tmp_path / "mine.yaml"
    p.write_text("kind: ramp\na: 0.2\ndims: [0.0, 1.0]\n")
    cfg = load_attack(p)
    assert cfg.a == 0.2 and cfg.dims == (0.0, 1.0)


@pytest.mark.parametrize(
    ("text", "field"),
    [
        ("kind: sinusoid\nfreq_hz: -1.0\n", "freq_hz"),
        ("kind: sinusoid\nfreq_hz: fast\n", "freq_hz"),
        ("kind: ramp\nslope: 0.1\n", "slope"),  # unknown key
        ("kind: ramp\nfreq_hz: 0.3\n", "freq_hz"),  # not a ramp parameter
        ("kind: covert\nmargin: 1.5\n", "margin"),
        ("kind: bias\ndims: [1.0, 0.5]\n", "dims[1]"),
        ("kind: bias\ndims: [0.0, 0.0]\n", "dims"),
        ("kind: wobble\n", "kind"),
        ("kind: replay\nrecord_s: 0\n", "record_s"),
        ("a: 0.1\n", "kind"),  # required
    ],
)
def test_bad_yaml_raises_config_error_naming_field(tmp_path, text, field):
    p = tmp_path / "bad.yaml"
    p.write_text(text)
    with pytest.raises(ConfigError) as err:
        load_attack(p)
    assert f"bad.yaml: {field} must be " in str(err.value)


def test_unknown_name_and_non_mapping():
    with pytest.raises(ConfigError, match="packaged names"):
        load_attack("nope")
    with pytest.raises(ConfigError, match="mapping"):
        attack_from_dict([1, 2])


def test_members_on_their_own_clocks():
    """A member reset later (smaller k) sees the same injection sequence, shifted in time."""
    cfg = attack_from_dict({"kind": "replay", "record_s": 0.05})
    attack = ScriptedAttack(cfg, start_s=0.02, dt_s=DT)
    comp = np.ones((2, N, N), dtype=bool)
    state = attack.reset(2, N)
    phis = []
    for k in range(12):
        ks = np.array([k, max(k - 3, 0)])
        x = np.broadcast_to((ks * 1.0)[:, None, None, None], (2, N, N, 2)).copy()
        state, phi = attack.inject(state, ks, ks * DT, x, comp)
        phis.append(phi[:, 0, 1, 0].copy())
    phis = np.array(phis)
    np.testing.assert_allclose(phis[3:, 1], phis[:-3, 0])
    assert np.any(phis[:, 0] != 0)


# --------------------------------------------------------------------------------------------
# One waveform code (issue 19): the sim's links and a policy's slots run the same kernel.


@pytest.mark.parametrize("kind", KINDS)
def test_the_waveform_kernel_on_slots_is_the_one_on_links(kind):
    """The links (B, N, N) flattened to slots (B, 1, N * N) give the same phi, bit for bit, and
    the same replay recording."""
    extra = {"random_phase": True} if kind == "sinusoid" else (
        {} if kind == "replay" else {"random_sign": True})
    attack = _attack(kind, **extra, **({"record_s": 0.04} if kind == "replay" else {}))
    state = attack.reset(B, N, _rngs(3))
    flat = (B, 1, N * N, 2)
    buffer = None if state.buffer is None else state.buffer.reshape(
        (B, attack.record_steps) + flat[1:]).copy()
    comp = _compromised()
    for k in range(30):
        ks, ts = np.full(B, k), np.full(B, k * DT)
        state, phi = attack.inject(state, k, k * DT, _x_true(k), comp)
        slots = attack.injection(ks, ts, attack.active(ts), state.sign.reshape(flat),
                                 state.phase.reshape(flat), buffer, _x_true(k).reshape(flat),
                                 comp.reshape(flat[:3]))
        np.testing.assert_array_equal(slots.reshape(phi.shape), phi)
    if buffer is not None:
        np.testing.assert_array_equal(buffer.reshape(state.buffer.shape), state.buffer)


def test_link_draws_are_the_reset_draws():
    cfg = AttackConfig(kind="sinusoid", random_phase=True, random_sign=True)  # no sign: sinusoid
    attack = ScriptedAttack(cfg, START, DT)
    state = attack.reset(B, N, _rngs(5))
    for b, rng in enumerate(_rngs(5)):
        sign, phase = link_draws(cfg, rng, (N, N, 2))
        np.testing.assert_array_equal(sign, np.ones((N, N, 2)))
        np.testing.assert_array_equal(phase, state.phase[b])
    sign, _ = link_draws(AttackConfig(kind="bias"), None, (4, 2))  # nothing random: no draw
    np.testing.assert_array_equal(sign, np.ones((4, 2)))


@pytest.mark.parametrize(("changes", "message"), [
    ({"dims": (0.0, 0.0)}, r"^dims must be \(P, Q\) flags with at least one 1\.0 \(a dimension "
                           r"attacked\), got tuple \(0\.0, 0\.0\)$"),
    ({"dims": (1.0, 2.0)}, r"^dims\[1\] must be one of 0\.0 or 1\.0, got float 2\.0$"),
    ({"kind": "exponential", "a": 0.0}, r"^a must be a number != 0 for the exponential attack"),
    ({"a": float("nan")}, r"^a must be a finite number, got float nan$"),
    ({"b_per_s": -1.0}, r"^b_per_s must be a finite number >= 0, got float -1\.0$"),
    ({"max_abs": 0.0}, r"^max_abs must be a finite number > 0 or None, got float 0\.0$"),
    ({"record_s": 61.0}, r"^record_s must be a finite number in \(0, 60\], got float 61\.0$"),
])
def test_attack_config_is_refused_in_the_one_format(changes, message):
    cfg = AttackConfig(**{"kind": "bias", **changes})
    with pytest.raises(ConfigError, match=message):
        validate_attack(cfg)
    with pytest.raises(ConfigError, match=message[1:]):
        ScriptedAttack(cfg, START, DT)


def test_wrong_types_and_the_clock_are_refused_in_the_one_format():
    with pytest.raises(ConfigTypeError, match=r"^random_sign must be a bool \(True or False\), "
                                              r"got int 1$"):
        validate_attack(AttackConfig(kind="bias", random_sign=1))
    with pytest.raises(ConfigTypeError, match=r"^src\.yaml: a must be a finite number, got str"):
        attack_from_dict({"kind": "bias", "a": "big"}, source="src.yaml")
    with pytest.raises(ConfigError, match=r"^start_s must be a finite number >= 0, got float -1"):
        ScriptedAttack(AttackConfig(kind="bias"), -1.0, DT)
    with pytest.raises(ConfigError, match=r"^dt_s must be a finite number > 0, got int 0$"):
        ScriptedAttack(AttackConfig(kind="bias"), START, 0)
