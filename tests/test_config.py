"""Scenario config: packaged files load; every kind of bad value raises one ConfigError."""

import copy

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rhpc_env.config import ConfigError, config_dir, load_config, scenario_from_dict


@pytest.fixture(scope="module")
def raw():
    return yaml.safe_load((config_dir() / "islanded.yaml").read_text())


def mutated(raw, edit):
    data = copy.deepcopy(raw)
    edit(data)
    return data


def expect_error(raw, edit, *fragments):
    with pytest.raises(ConfigError) as err:
        scenario_from_dict(mutated(raw, edit))
    for fragment in fragments:
        assert fragment in str(err.value), str(err.value)
    return str(err.value)


@pytest.mark.parametrize("name", ["islanded", "grid_connected"])
def test_packaged_configs_load(name):
    cfg = load_config(name)
    assert cfg.n_dg == 5 and cfg.mode == name
    assert [dg.kind for dg in cfg.dgs] == ["gfm", "gfl", "gfm", "gfl", "gfl"]
    assert [dg.bus for dg in cfg.dgs] == [5, 12, 24, 17, 32]
    assert cfg.dgs[1].q_mvar == 0.3  # the paper's "3.0" read as 0.3 MVAr


def test_inverted_limits(raw):
    def edit(d):
        d["dgs"][1]["p_min_mw"], d["dgs"][1]["p_max_mw"] = 0.5, 0.3
    expect_error(raw, edit, "dgs[1].p_min_mw", "must be < p_max_mw")


def test_zero_width_limits(raw):
    def edit(d):
        d["dgs"][1]["q_min_mvar"] = d["dgs"][1]["q_max_mvar"] = -0.2
    expect_error(raw, edit, "dgs[1].q_min_mvar")


def test_base_below_min_base(raw):
    def edit(d):
        d["dgs"][0]["p_mw"] = 0.001
    expect_error(raw, edit, "dgs[0].p_mw", "min_base")


def test_negative_base_is_allowed_for_charging_storage(raw):
    def edit(d):
        d["dgs"][4].update(p_mw=-0.2, p_min_mw=-0.5, p_max_mw=0.3)
    assert scenario_from_dict(mutated(raw, edit)).dgs[4].p_mw == -0.2


def test_setpoint_outside_limits(raw):
    def edit(d):
        d["dgs"][3]["p_mw"] = 0.6
    expect_error(raw, edit, "dgs[3].p_mw", "outside its limits [0.3, 0.5]")


def test_bus_not_in_network(raw):
    def edit(d):
        d["dgs"][2]["bus"] = 33
    expect_error(raw, edit, "dgs[2].bus", "[0, 32]")


def test_two_dgs_on_one_bus(raw):
    def edit(d):
        d["dgs"][2]["bus"] = 5
    expect_error(raw, edit, "dgs[2].bus", "DG1")


def test_dg_on_pcc_bus_grid_connected(raw):
    def edit(d):
        d["mode"] = "grid_connected"
        d["dgs"][4]["bus"] = 0
    expect_error(raw, edit, "dgs[4].bus", "PCC")


def test_unknown_key(raw):
    def edit(d):
        d["network"]["load_scal"] = 1.0
    expect_error(raw, edit, "network.load_scal", "unknown key", "load_scale")


def test_unknown_top_level_key(raw):
    expect_error(raw, lambda d: d.update(episode_length=3), "episode_length", "unknown key")


def test_wrong_type(raw):
    def edit(d):
        d["dgs"][0]["p_mw"] = "0.8"
    expect_error(raw, edit, "dgs[0].p_mw", "expected a number")


def test_bool_is_not_a_number(raw):
    expect_error(raw, lambda d: d.update(episode_steps=True), "episode_steps", "integer")


def test_non_positive_time_step(raw):
    expect_error(raw, lambda d: d.update(dt_s=0.0), "dt_s", "> 0")
    expect_error(raw, lambda d: d.update(dt_s=-0.01), "dt_s", "> 0")


def test_bad_mode(raw):
    expect_error(raw, lambda d: d.update(mode="offgrid"), "mode", "islanded")


def test_gfl_needs_finite_limits(raw):
    def edit(d):
        d["dgs"][1]["p_max_mw"] = None
    expect_error(raw, edit, "dgs[1]", "GFL")


def test_ramp_times_must_increase(raw):
    def edit(d):
        d["load"]["ramp"]["points"] = [[0.0, 0, 0], [1.0, 0.1, 0], [0.5, 0.2, 0]]
    expect_error(raw, edit, "load.ramp.points", "increasing")


def test_unknown_packaged_name():
    with pytest.raises(ConfigError, match="packaged names"):
        load_config("islandd")


def test_comm_edge_naming_unknown_dg(raw):
    def edit(d):
        d["comm"] = {"edges": [["DG1", "DG9"]]}
    expect_error(raw, edit, "comm.edges[0]", "DG9")


# A random walk over config mutations: the loader either returns a config or raises ConfigError.
FIELDS = [
    ("dt_s",), ("episode_steps",), ("min_base",), ("mode",), ("reference_gfm",),
    ("network", "load_scale"), ("network", "slack_vm_pu"), ("tertiary", "method"),
    ("dgs", 0, "p_mw"), ("dgs", 1, "p_min_mw"),
    ("dgs", 1, "p_max_mw"), ("dgs", 2, "bus"), ("dgs", 3, "q_mvar"), ("dgs", 4, "kind"),
    ("dgs", 0, "droop_p_hz_per_mw"), ("load", "profile"), ("powerflow", "tol_pu"),
    ("powerflow", "max_iter"), ("control", "c"), ("comm", "loss_prob"), ("fdi", "f"),
    ("dgs",), ("load",), ("nonsense_key",),
]
VALUES = st.one_of(
    st.none(), st.booleans(), st.integers(-50, 50),
    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=8),
    st.lists(st.integers(-2, 2), max_size=3), st.dictionaries(st.text(max_size=4), st.integers()),
    st.sampled_from(["islanded", "grid_connected", "gfm", "gfl", "table", "opf", "ramp", "ou"]),
)


@settings(
    max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(edits=st.lists(st.tuples(st.sampled_from(FIELDS), VALUES), min_size=1, max_size=3))
def test_random_configs_load_or_raise_config_error(raw, edits):
    data = copy.deepcopy(raw)
    for path, value in edits:
        node = data
        for key in path[:-1]:
            if isinstance(node, dict):
                node = node.setdefault(key, {})
            elif isinstance(node, list) and isinstance(key, int) and key < len(node):
                node = node[key]
        if isinstance(node, dict):
            node[path[-1]] = value
        elif isinstance(node, list) and isinstance(path[-1], int) and path[-1] < len(node):
            node[path[-1]] = value
    try:
        cfg = scenario_from_dict(data)
    except ConfigError:
        return
    assert cfg.dt_s > 0 and cfg.n_dg >= 1


def test_graph_violating_assumption2_fails_at_load(raw):
    def edit(d):  # DG5 (a GFL) talks to nobody
        d["comm"] = {"edges": [["DG1", "DG2"], ["DG2", "DG3"], ["DG3", "DG4"], ["DG1", "DG3"]]}
    expect_error(raw, edit, "comm.edges", "DG5", "Assumption 2")


def test_graph_in_two_parts_fails_at_load(raw):
    def edit(d):  # {DG1, DG2} and {DG3, DG4, DG5}: each has a pinned GFM, so Assumption 2 holds
        d["comm"] = {"edges": [["DG1", "DG2"], ["DG3", "DG4"], ["DG4", "DG5"]]}
    expect_error(raw, edit, "comm.edges", "falls into 2 parts", "['DG1', 'DG2']")


def test_wmsr_f_above_the_in_degrees_fails_at_load(raw):
    def edit(d):
        d["control"].update(protocol="wmsr", wmsr_f=4)
    expect_error(raw, edit, "control.wmsr_f = 4", "DG1 (4)", "Allowed range is [0, 2]")


def test_gfl_x_values(raw):
    expect_error(raw, lambda d: d.setdefault("control", {}).update(gfl_x="output"),
                 "control.gfl_x", "commanded")
    assert scenario_from_dict(mutated(raw, lambda d: d.setdefault("control", {}).update(
        gfl_x="measured"))).control.gfl_x == "measured"


def test_packaged_scenarios_default_to_the_dynamic_model_and_10_s():
    for name in ("islanded", "grid_connected"):
        cfg = load_config(name)
        assert cfg.physics == "dynamic" and cfg.episode_steps * cfg.dt_s == pytest.approx(10.0)


def test_removed_field_is_named_with_what_to_do(raw):
    expect_error(raw, lambda d: d["tertiary"].update(period_steps=10), "tertiary.period_steps",
                 "removed", "delete the key")
