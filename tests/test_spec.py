"""The env package's structure (issue 19): the spec's tables are its data, params apart from
state, steps that return a new state, one validator for the options."""

import dataclasses
import inspect

import numpy as np
import pytest

import rhpc_env
from rhpc_env.config.fields import rules
from rhpc_env.envs import core, info, spec
from rhpc_env.envs.options import EnvOptions
from rhpc_env.envs.parallel import RHPCParallelEnv
from rhpc_env.errors import ConfigError, ConfigTypeError

PRED = "hold"


def docstring_tables(doc: str) -> dict[str, str]:
    """The markdown table under each role's heading ("**attacker**: ...") of the observation
    spaces' section of a docstring, dedented."""
    lines = inspect.cleandoc(doc).splitlines()
    section = lines.index("## Observation spaces (Box, float32, bounds per feature; fixed at "
                          "construction)")
    tables = {}
    for role in spec.ROLES:
        head = next(k for k in range(section, len(lines))
                    if lines[k].startswith(f"**{role}**:"))
        first = next(k for k in range(head, len(lines)) if lines[k].startswith("|"))
        last = first
        while last < len(lines) and lines[last].startswith("|"):
            last += 1
        tables[role] = "\n".join(lines[first:last])
    return tables


@pytest.mark.parametrize("role", spec.ROLES)
def test_the_spec_tables_in_the_docstring_are_the_layouts_data(role):
    """Any difference between the ParallelEnv docstring's table and the one the layout data
    gives fails: edit ``rhpc_env.envs.spec.OBSERVATIONS`` and paste ``markdown_table``."""
    assert docstring_tables(RHPCParallelEnv.__doc__)[role] == spec.markdown_table(role)


def test_the_table_finder_sees_an_edit():
    doc = RHPCParallelEnv.__doc__.replace("| CUSUM statistic g of the link ",
                                          "| CUSUM statistics g of the link")
    assert docstring_tables(doc)["attacker"] != spec.markdown_table("attacker")


def test_every_feature_is_in_its_table_and_the_layout_sizes_are_the_spec():
    for role in spec.ROLES:
        table = spec.markdown_table(role)
        for group in spec.OBSERVATIONS[role]:
            for field in group.fields:
                assert f"| {field.name} " in table
    sizes = {"S": 5, "N": 5, "E": 18}
    assert spec.build_layout("attacker", sizes).low.shape == (14 * 5 + 2,)
    assert spec.build_layout("attacker", sizes, True).low.shape == (14 * 5 + 4 * 5 + 4,)
    assert spec.build_layout("defender", sizes).low.shape == (6 * 5 + 7 * 18 + 5,)
    assert spec.LINK_FIELDS == ("fresh", "chi2", "cusum", "weight", "alarm_chi2", "alarm_cusum",
                                "alarm_attention")


def test_the_kernels_offsets_are_the_layouts():
    """The observation kernels write at fixed offsets (14 per slot; 6 N, 7 per link): the
    layout data must put the features there."""
    sizes = {"S": 3, "N": 4, "E": 7}
    att = spec.build_layout("attacker", sizes, True).index
    assert att["sent"][1].tolist() == [14, 15] and att["valid"].tolist() == [13, 27, 41]
    assert att["time"] == 42 and att["x"][0].tolist() == [44, 45]
    dfd = spec.build_layout("defender", sizes).index
    assert dfd["ref"].tolist() == [24, 25] and dfd["freq"] == 26
    assert dfd["fresh"][0] == 27 and dfd["time"] == 27 + 7 * 7


def test_params_are_constant_and_a_step_returns_a_new_state():
    env = rhpc_env.parallel_env(predictor=PRED, episode_steps=205)
    c = env.core
    env.reset(seed=0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        c.env_params.num_envs = 2  # type: ignore[misc]
    before = c.env_state
    x_before = before.sim.x.copy()
    actions = {a: np.ones(env.action_space(a).shape, np.float32) for a in env.agents}
    for _ in range(201):  # past fdi.start_s: the injection acts
        env.step(actions)
    after = c.env_state
    assert after is not before and after.sim is c.state
    np.testing.assert_array_equal(before.sim.x, x_before)  # the old state is untouched
    assert np.any(after.memory.phi != 0) and not np.any(before.memory.phi)
    state, rewards, terminated, truncated = core.step(c.env_params, after,
                                                      actions["attacker"], actions["defender"])
    assert state.sim.k[0] == after.sim.k[0] + 1 and c.env_state is after
    assert set(rewards) == {"attacker", "defender"} and terminated.shape == truncated.shape


def test_info_modes_from_the_state():
    env = rhpc_env.parallel_env(predictor=PRED, agents=["defender"], attacks=["bias", "none"])
    env.reset(seed=0)
    p, s = env.core.env_params, env.core.env_state
    full = info.build_info(p, s, 0)
    flat = info.build_info(p, s, 0, "flat")
    assert info.build_info(p, s, 0, "minimal") == {}
    assert flat["grid.vm_pu"] is not None and "attack_id" in flat and "attack" in full
    batch = info.full_info(p, s)
    assert info.row_info(batch, 0)["k"] == full["k"] == 0
    assert info.link_labels(p)[0] == env.core.link_labels()[0]


def test_every_scalar_option_declares_its_rule_beside_it():
    declared = rules(EnvOptions)
    scalar = {f.name for f in dataclasses.fields(EnvOptions)} - {"attacks", "compromised_links"}
    assert set(declared) == scalar
    with pytest.raises(ConfigTypeError, match=r"twin must be a bool \(True or False\) or None, "
                                              r"got str 'no'"):
        EnvOptions(twin="no")
    with pytest.raises(ConfigError, match=r"episode_steps must be an integer in \[1, 1000000\] "
                                          r"or None, got int 0"):
        EnvOptions(episode_steps=0)
    with pytest.raises(ConfigTypeError, match=r"attacks must be None, 'suite'.*, got int 3"):
        EnvOptions(attacks=3)


def test_old_import_paths_of_the_core_still_work():
    from rhpc_env.envs.core import (  # noqa: F401
        COMPILE_NOTICE,
        INFO_MODES,
        LINK_FIELDS,
        TERM_CLIP,
        TERM_NAMES,
        EnvOptions,
        Field,
        Group,
        RHPCCore,
        action_to_sigma,
        announce_compilation,
        cached_params,
        check_info_mode,
        flat_action,
        reset_options,
        resolve_config,
        row_info,
        sigma_to_action,
        spec_table,
    )
