"""Scenario config: packaged files load; every kind of bad value raises one ConfigError, in the
one format, its range declared beside the field (rhpc_env.config.schema); the package split by
owner (schema, loading, files, fields) and re-exported."""

import copy
import dataclasses
import typing

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import rhpc_env.config
import rhpc_env.errors
from rhpc_env.config import (
    ConfigError,
    ConfigTypeError,
    DynamicsParams,
    build_dataclass,
    config_dir,
    files,
    load_config,
    loading,
    scenario_from_dict,
    schema,
)
from rhpc_env.config.fields import Choice, Each, Float, OneOf, Str, rule_of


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
    expect_error(raw, edit, "dgs[3].p_mw must be within its limits [0.3, 0.5], got float 0.6")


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
    expect_error(raw, edit, "network.load_scal must be a key of network, one of ['load_scale'",
                 "got str 'load_scal'")


def test_unknown_top_level_key(raw):
    expect_error(raw, lambda d: d.update(episode_length=3),
                 "episode_length must be a key of ScenarioConfig, one of ['comm'")


def test_wrong_type(raw):
    def edit(d):
        d["dgs"][0]["p_mw"] = "0.8"
    expect_error(raw, edit, "dgs[0].p_mw must be a finite number, got str '0.8'")
    with pytest.raises(ConfigTypeError):  # a wrong type is also a TypeError
        scenario_from_dict(mutated(raw, edit))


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
    expect_error(raw, edit, "comm.edges must be links that join the DGs into one graph",
                 "got 2 parts, ['DG1', 'DG2']")


def test_wmsr_f_above_the_in_degrees_fails_at_load(raw):
    def edit(d):
        d["control"].update(protocol="wmsr", wmsr_f=4)
    expect_error(raw, edit, "control.wmsr_f must be an integer in [0, 2] for this graph",
                 "with F = 4", "DG1 (4)", "got int 4")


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


# --------------------------------------------------------------------------------------------
# One validation style (issue 19): ranges beside the fields, one error format, the package split.


def scenario_classes():
    """Every dataclass of the scenario schema, from ScenarioConfig down."""
    found, todo = [], [schema.ScenarioConfig]
    while todo:
        cls = todo.pop()
        found.append(cls)
        for f in dataclasses.fields(cls):
            tp = typing.get_type_hints(cls)[f.name]
            inner = [tp, *typing.get_args(tp)]
            todo += [t for t in inner if dataclasses.is_dataclass(t) and t not in found + todo]
    return found


def test_every_scalar_field_declares_its_range_beside_it():
    """A field of the schema is a section (a dataclass), the DGs, or carries its Rule."""
    missing = []
    for cls in scenario_classes():
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            tp = hints[f.name]
            section = dataclasses.is_dataclass(tp) or any(
                dataclasses.is_dataclass(t) for t in typing.get_args(tp))
            if not section and rule_of(cls, f.name) is None:
                missing.append(f"{cls.__name__}.{f.name}")
    assert len(scenario_classes()) == 14
    assert missing == []


PUBLIC = ["MAX_EPISODE_STEPS", "N_BUS_CASE33BW", "REMOVED_FIELDS", "AttentionConfig",
          "CommConfig", "ConfigError", "ConfigTypeError", "ControlConfig", "DGConfig",
          "DetectorConfig", "DynamicsParams", "FDIConfig", "LoadConfig", "NetworkConfig",
          "OUConfig", "Physics", "PowerFlowConfig", "RampConfig", "ScenarioConfig",
          "TertiaryConfig", "build_dataclass", "build_graph", "config_dir", "load_config",
          "packaged_names", "read_yaml", "resolve_path", "scenario_from_dict", "validate"]


def test_the_package_reexports_each_owner_s_names():
    """``from rhpc_env.config import X`` for every name in use; each owned by one module."""
    assert sorted(rhpc_env.config.__all__) == sorted(PUBLIC)
    owners = {"schema": schema, "loading": loading, "files": files, "errors": rhpc_env.errors}
    for name in PUBLIC:
        homes = [m for m in owners.values() if name in getattr(m, "__all__", ())]
        assert homes, name
        assert all(getattr(m, name) is getattr(rhpc_env.config, name) for m in homes), name
    assert loading.resolve_path is files.resolve_path  # the file helpers, re-exported


@pytest.mark.parametrize(("path", "value", "message"), [
    (("dt_s",), 0.0, "dt_s must be a finite number > 0, got float 0.0"),
    (("episode_steps",), 0, "episode_steps must be an integer in [1, 1000000], got int 0"),
    (("episode_steps",), 2.5, "episode_steps must be an integer, got float 2.5"),  # YAML types
    (("min_base",), -0.01, "min_base must be a finite number > 0, got float -0.01"),
    (("min_base",), float("nan"), "min_base must be a finite number, got float nan"),
    (("physics",), "rms", "physics must be one of 'quasi_static' or 'dynamic', got str 'rms'"),
    (("reference_gfm",), 3, "reference_gfm must be a string, got int 3"),
    (("network", "slack_vm_pu"), 1.2,
     "network.slack_vm_pu must be a finite number in [0.9, 1.1], got float 1.2"),
    (("tertiary", "method"), "lp", "tertiary.method must be one of 'table' or 'opf', got str"),
    (("dgs", 1, "droop_p_hz_per_mw"), -0.5,
     "dgs[1].droop_p_hz_per_mw must be a finite number > 0, got float -0.5"),
    (("dgs", 2, "cost_c2_per_mw2h"), -1, "dgs[2].cost_c2_per_mw2h must be a finite number >= 0"),
    (("dgs", 1, "p_max_mw"), "big", "dgs[1].p_max_mw must be a finite number, got str 'big'"),
    (("dgs", 0, "kind"), "pv", "dgs[0].kind must be one of 'gfm' or 'gfl', got str 'pv'"),
    (("load", "ramp", "points"), [[0.0, 0.0, 0.0], [1.0, float("inf"), 0.0]],
     "load.ramp.points[1][1] must be a finite number, got float inf"),
    (("load", "ou", "max_step_q_mvar"), 0, "load.ou.max_step_q_mvar must be a finite number > 0"),
    (("powerflow", "tol_pu"), 1e-3, "powerflow.tol_pu must be a finite number in (0, 0.0001]"),
    (("powerflow", "max_iter"), 0, "powerflow.max_iter must be an integer in [1, 10000], got int"),
    (("control", "c"), 1.5, "control.c must be a finite number in (0, 1], got float 1.5"),
    (("control", "boundary_tol"), 0.1,
     "control.boundary_tol must be a finite number in (0, 0.1), got float 0.1"),
    (("control", "wmsr_f"), -1, "control.wmsr_f must be an integer >= 0, got int -1"),
    (("control", "attention", "window"), 0, "control.attention.window must be an integer in "
                                            "[1, 1000], got int 0"),
    (("control", "attention", "sigma"), [2.0, -1.0, 2.0],
     "control.attention.sigma[1] must be a finite number >= 0, got float -1.0"),
    (("comm", "loss_prob"), 1.0, "comm.loss_prob must be a finite number in [0, 1), got float"),
    (("comm", "directed"), "yes", "comm.directed must be a bool (True or False), got str 'yes'"),
    (("fdi", "f"), -1, "fdi.f must be an integer >= 0, got int -1"),
    (("fdi", "start_s"), -1.0, "fdi.start_s must be a finite number >= 0, got float -1.0"),
    (("detectors", "residual_std"), [0.01, 0.0],
     "detectors.residual_std[1] must be a finite number > 0, got float 0.0"),
    (("detectors", "attention_threshold"), 1.0,
     "detectors.attention_threshold must be a finite number in [0, 1), got float 1.0"),
    (("detectors", "attention_steps"), 0, "detectors.attention_steps must be an integer >= 1"),
    (("dynamics", "current_limit_pu"), 20.0,
     "dynamics.current_limit_pu must be a finite number in (0, 10] or None, got float 20.0"),
])
def test_each_field_range_is_refused_in_the_one_format(raw, path, value, message):
    def edit(d):
        node = d
        for key in path[:-1]:
            node = node.setdefault(key, {}) if isinstance(node, dict) else node[key]
        node[path[-1]] = value
    expect_error(raw, edit, message)


@pytest.mark.parametrize(("edit", "message"), [
    (lambda d: d.update(dgs=[]), "dgs must be a list of at least one DG, got tuple ()"),
    (lambda d: [dg.update(kind="gfl", p_min_mw=0.1, p_max_mw=1.0, q_min_mvar=-1.0,
                          q_max_mvar=1.0) for dg in d["dgs"]],
     "dgs must be a list with at least one GFM unit (the voltage backbone), got kinds"),
    (lambda d: d["dgs"][3].update(name="DG1"), "dgs[3].name must be a name no other DG has, "
                                               "got str 'DG1'"),
    (lambda d: d["dgs"][0].pop("bus"), "dgs[0].bus must be set (it has no default), got nothing"),
    (lambda d: d.update(reference_gfm="DG2"),
     "reference_gfm must be the name of a GFM unit, one of ['DG1', 'DG3'], got str 'DG2'"),
    (lambda d: d["load"]["ramp"].update(points=[[-1.0, 0.0, 0.0]]),
     "load.ramp.points[0][0] must be a time >= 0, got float -1.0"),
    (lambda d: d["load"]["ramp"].update(points=[[0.0, 0.0]]),
     "load.ramp.points[0] must be a list of 3 items, got list [0.0, 0.0]"),
    (lambda d: d["load"].update(profile="csv", csv_path=None),
     "load.csv_path must be a path to a CSV file when load.profile is 'csv', got NoneType None"),
    (lambda d: d.setdefault("control", {}).update(pinning_gain=30.0),
     "control.pinning_gain must be at most 1 / c = 20 (c * pinning_gain must lie in [0, 1]), "
     "got float 30.0"),
    (lambda d: d.setdefault("control", {}).update(pinned=["DG2"]),
     "control.pinned[0] must be the name of a GFM unit, one of ['DG1', 'DG3'], got str 'DG2'"),
    (lambda d: d.setdefault("comm", {}).update(tau_max_s=2.0),
     "comm.tau_max_s must be a finite number in [0, 1] (100 steps), got float 2.0"),
    (lambda d: d.setdefault("fdi", {}).update(per_node=2),
     "fdi.per_node must be an integer in [0, f = 1], got int 2"),
    (lambda d: d.setdefault("fdi", {}).update(links=[["DG1", "DG7"]]),
     "fdi.links[0] must be a pair of DG names, each one of ['DG1', 'DG2', 'DG3', 'DG4', 'DG5'], "
     "got tuple ('DG1', 'DG7')"),
    (lambda d: d.setdefault("comm", {}).update(edges=[["DG1", "DG1"]]),
     "comm.edges[0] must be a pair of two different DGs"),
    (lambda d: d.update(load=[1]), "load must be a mapping, got list [1]"),
])
def test_rules_across_fields_are_refused_in_the_one_format(raw, edit, message):
    expect_error(raw, edit, message)


def test_replace_validates_and_stores_plain_values():
    cfg = load_config("islanded")
    new = cfg.replace(dt_s=np.float64(0.01), episode_steps=np.int64(50))
    assert type(new.dt_s) is float and type(new.episode_steps) is int
    attention = dataclasses.replace(cfg.control.attention, sigma=[1, 2, 3])
    new = cfg.replace(control=dataclasses.replace(cfg.control, attention=attention))
    assert new.control.attention.sigma == (1.0, 2.0, 3.0)
    with pytest.raises(ConfigTypeError, match=r"episode_steps must be an integer in \[1, "):
        cfg.replace(episode_steps=True)
    with pytest.raises(ConfigError, match=r"^dynamics\.x_c_pu must be a finite number in \(0, 1\]"):
        DynamicsParams(x_c_pu=2.0)  # a section that checks itself on construction


def test_the_validator_s_lists_and_numeric_choices():
    each = Each(Float(0))
    assert each.check("s", [1, 2.5]) == (1.0, 2.5)
    with pytest.raises(ConfigError, match=r"^s\[1\] must be a finite number >= 0, got int -1$"):
        each.check("s", (0, -1))
    with pytest.raises(ConfigTypeError, match=r"^s must be a list of items each a finite number "
                                              r">= 0, got int 3$"):
        each.check("s", 3)
    assert Each(Str(), optional=True).check("p", None) is None
    flag = Choice(0.0, 1.0)
    assert flag.check("d", 1) == 1.0 and type(flag.check("d", np.int64(1))) is float
    with pytest.raises(ConfigTypeError, match=r"^d must be one of 0.0 or 1.0, got bool True$"):
        flag.check("d", True)
    with pytest.raises(ConfigError, match=r"^d must be one of 0.0 or 1.0, got float 0.5$"):
        flag.check("d", 0.5)
    assert OneOf(typing.Literal["a", "b"]).choices == ("a", "b")


def test_build_dataclass_names_fields_through_label():
    @dataclasses.dataclass(frozen=True)
    class Args:
        steps: int = 3
        names: tuple[str, ...] = ()

    def label(name):
        return "--" + name.replace("_", "-")

    assert build_dataclass(Args, {"steps": 4, "names": ["a"]}) == Args(4, ("a",))
    with pytest.raises(ConfigTypeError, match=r"^--steps must be an integer, got str 'x'$"):
        build_dataclass(Args, {"steps": "x"}, label=label)
    with pytest.raises(ConfigError, match=r"^--nmes must be a key of Args, one of \['names', "
                                          r"'steps'\], got str 'nmes'$"):
        build_dataclass(Args, {"nmes": 1}, label=label)
    with pytest.raises(ConfigTypeError, match=r"^--names\[1\] must be a string, got int 2$"):
        build_dataclass(Args, {"names": ["a", 2]}, label=label)
