"""The training config: validation naming the field, presets, hashability, static keys."""

import dataclasses
import math

import jax.numpy as jnp
import numpy as np
import pytest

from jaxplan.config import ALGORITHMS, Config, field_names
from jaxplan.env.gridworld import value_range
from jaxplan.presets import preset

DQN_ALGORITHMS = ("dqn", "double", "dueling", "double_dueling")


def _raises_naming(field: str, **kwargs):
    with pytest.raises(ValueError) as info:
        Config(**kwargs)
    message = str(info.value)
    assert f"{field}:" in message, message
    return message


@pytest.mark.parametrize(
    ("field", "value"),
    [("algorithm", "a2c"), ("network", "transformer"), ("loss", "l1"), ("optimizer", "lion"), ("init", "xavier")],
)
def test_unknown_choice_names_the_field_and_value(field, value):
    message = _raises_naming(field, **{field: value})
    assert repr(value) in message


@pytest.mark.parametrize("value", [-0.1, 1.01, 2, math.nan, math.inf, -math.inf])
def test_discount_outside_unit_interval(value):
    _raises_naming("discount", discount=value)


@pytest.mark.parametrize("value", [0.0, 0, 1.0, 1])
def test_discount_bounds_are_allowed(value):
    assert Config(discount=value).discount == value


@pytest.mark.parametrize("value", [0.0, -1e-3, math.nan, math.inf, -math.inf, True, "0.001", None])
def test_learning_rate_not_positive_or_not_finite(value):
    _raises_naming("lr", lr=value)


def test_batch_larger_than_buffer():
    message = _raises_naming("batch_size", batch_size=65, buffer_size=64, learning_starts=100)
    assert "buffer_size" in message


def test_batch_equal_to_buffer_is_allowed():
    Config(batch_size=64, buffer_size=64)


def test_learning_start_smaller_than_batch():
    message = _raises_naming("learning_starts", learning_starts=63, batch_size=64, total_steps=1063, log_every=100)
    assert "batch_size" in message


@pytest.mark.parametrize("field", ["eps_start", "eps_end"])
@pytest.mark.parametrize("value", [-0.01, 1.5, math.nan, math.inf])
def test_epsilon_outside_unit_interval(field, value):
    others = {"eps_start": 1.0, "eps_end": 0.0}
    others[field] = value
    _raises_naming(field, **others)


def test_rising_epsilon_schedule():
    message = _raises_naming("eps_end", eps_start=0.1, eps_end=0.5)
    assert "rise" in message


def test_constant_epsilon_schedule_is_allowed():
    assert Config(eps_start=0.3, eps_end=0.3).eps_end == 0.3


@pytest.mark.parametrize(
    "field", ["target_period", "train_freq", "total_steps", "buffer_size", "batch_size", "learning_starts"]
)
@pytest.mark.parametrize("value", [0, -5, 2.5, True])
def test_non_positive_integer_fields(field, value):
    _raises_naming(field, **{field: value})


@pytest.mark.parametrize("hidden", [(0,), (64, -1), (64, 2.5), (True,), "64"])
def test_non_positive_hidden_widths(hidden):
    _raises_naming("hidden", hidden=hidden)


@pytest.mark.parametrize("tau", [0.0, -0.5, 1.5, math.nan])
def test_tau_outside_half_open_unit_interval(tau):
    _raises_naming("tau", tau=tau)


@pytest.mark.parametrize("value", [-0.1, 1.5, math.nan, True, "0.1"])
def test_lr_decay_to_is_a_fraction(value):
    _raises_naming("lr_decay_to", lr_decay_to=value)


@pytest.mark.parametrize("value", ["yes", 1, None])
def test_keep_best_is_a_bool(value):
    _raises_naming("keep_best", keep_best=value)


def test_several_problems_are_reported_together():
    with pytest.raises(ValueError) as info:
        Config(algorithm="nope", lr=-1.0, discount=1.5, eps_start=0.1, eps_end=0.2, target_period=0, hidden=(0,))
    message = str(info.value)
    for field in ("algorithm", "lr", "discount", "eps_end", "target_period", "hidden"):
        assert f"{field}:" in message, message
    assert message.startswith("6 problems")


def test_total_steps_must_leave_whole_metric_rows():
    _raises_naming("total_steps", total_steps=25_500, learning_starts=1_000, log_every=1_000)
    _raises_naming("total_steps", total_steps=1_000, learning_starts=1_000, log_every=1_000)


def test_network_and_observation_must_fit_together():
    _raises_naming("network", network="cnn", obs_mode="offset")
    _raises_naming("network", network="table", obs_mode="onehot")  # table only for tabular
    _raises_naming("network", algorithm="tabular", network="mlp")


def test_bad_map_or_time_limit_is_reported():
    with pytest.raises(ValueError, match="max_steps"):
        Config(max_steps=0)
    with pytest.raises(ValueError):
        Config(map="no-such-map")


def test_replace_validates_again_and_rejects_unknown_keys():
    config = Config()
    assert config.replace(lr=0.5).lr == 0.5
    with pytest.raises(ValueError, match="lr:"):
        config.replace(lr=-0.5)
    with pytest.raises(ValueError, match="learning_rate"):
        config.replace(learning_rate=0.5)


# --------------------------------------------------------------------------- presets


@pytest.mark.parametrize("name", ["paper", "default", "rainbow"])
@pytest.mark.parametrize("algorithm", [*ALGORITHMS, "improved"])
def test_every_preset_builds(algorithm, name):
    config = preset(algorithm, name)
    assert config.algorithm == ("double_dueling" if algorithm == "improved" else algorithm)
    assert config.num_rows > 0


def test_improved_is_an_alias_of_double_dueling():
    assert preset("improved", "paper") == preset("double_dueling", "paper")
    assert Config(algorithm="improved").algorithm == "double_dueling"


@pytest.mark.parametrize("algorithm", DQN_ALGORITHMS)
def test_paper_preset_is_table_one_with_the_tutorial_loop(algorithm):
    c = preset(algorithm, "paper")
    assert c.discount == 0.9
    assert c.eps_start == c.eps_end == 0.1  # greedy probability 0.9, fixed
    assert c.buffer_size == 500
    assert c.target_period == 200 and c.tau == 1.0  # hard copy every 200 learn steps
    assert c.batch_size == 32
    assert c.learning_starts == 200
    assert c.train_freq == 5
    assert c.optimizer == "rmsprop"
    assert c.lr == 1e-3
    assert c.hidden == (10,)
    assert c.loss == "mse"
    assert c.network == "mlp" and c.obs_mode == "offset" and c.init == "tutorial"


@pytest.mark.parametrize("algorithm", DQN_ALGORITHMS)
def test_preset_double_and_dueling_flags(algorithm):
    c = preset(algorithm, "default")
    assert c.double == (algorithm in ("double", "double_dueling"))
    assert c.dueling == (algorithm in ("dueling", "double_dueling"))
    assert bool(c.hyperparams().double) == c.double


def test_tabular_preset_is_a_q_table_on_one_hot_cells():
    for name in ("paper", "default"):
        c = preset("tabular", name)
        assert c.network == "table" and c.obs_mode == "onehot"
    assert preset("tabular", "paper").eps_start == preset("tabular", "paper").eps_end == 0.1


def test_preset_overrides_and_errors():
    assert preset("dqn", "default", lr=0.01, map="tutorial-4x4").lr == 0.01
    with pytest.raises(ValueError, match="preset"):
        preset("dqn", "fancy")
    with pytest.raises(ValueError, match="learning_rate"):
        preset("dqn", "default", learning_rate=0.1)
    with pytest.raises(ValueError, match="algorithm:"):
        preset("sarsa", "default")


# --------------------------------------------------------------------------- frozen, hashable, static


def test_config_is_frozen_and_hashable():
    c = preset("dqn", "paper")
    with pytest.raises(dataclasses.FrozenInstanceError):
        c.lr = 0.5
    assert hash(c) == hash(preset("dqn", "paper"))
    assert c == preset("dqn", "paper")
    assert len({c, preset("dqn", "paper"), preset("double", "paper")}) == 2
    assert isinstance(c.hidden, tuple)
    assert Config(hidden=[32, 32]).hidden == (32, 32)  # lists are frozen into tuples
    hash(Config(hidden=[32, 32]))


def test_to_dict_round_trips():
    c = preset("dueling", "default", map="tutorial-4x4")
    d = c.to_dict()
    assert set(d) == set(field_names())
    assert Config(**d) == c


def test_hyperparams_carry_the_traced_fields():
    c = preset("double", "default", lr=3e-4, discount=0.95, tau=0.5, target_period=7)
    hp = c.hyperparams()
    assert float(hp.lr) == pytest.approx(3e-4)
    assert float(hp.discount) == pytest.approx(0.95)
    assert float(hp.tau) == 0.5
    assert int(hp.target_period) == 7 and hp.target_period.dtype == jnp.int32
    assert bool(hp.double)


def test_static_key_shares_compiles_between_double_and_plain_targets():
    shape = (5, 5)
    for name in ("paper", "default"):
        dqn, double = preset("dqn", name), preset("double", name)
        dueling, both = preset("dueling", name), preset("double_dueling", name)
        assert dqn.static_key(shape) == double.static_key(shape)
        assert dqn.static_key() == double.static_key() and dueling.static_key() == both.static_key()
        assert dueling.static_key(shape) == both.static_key(shape)
        assert dqn.static_key(shape) != dueling.static_key(shape)
        assert preset("tabular", name).static_key(shape) != dqn.static_key(shape)
        hash(dqn.static_key(shape))


def test_static_key_ignores_traced_fields_but_not_shapes():
    base = preset("dqn", "default")
    traced = base.replace(lr=0.1, discount=0.5, eps_start=0.5, eps_end=0.1, eps_decay_steps=7, tau=0.1, target_period=3)
    assert traced.static_key((5, 5)) == base.static_key((5, 5))
    assert base.replace(map="tutorial-4x4", max_steps=50).static_key((5, 5)) == base.static_key((5, 5))
    assert base.static_key((4, 4)) != base.static_key((5, 5))
    for change in (dict(buffer_size=5000), dict(batch_size=32), dict(hidden=(32,)), dict(loss="mse")):
        assert base.replace(**change).static_key((5, 5)) != base.static_key((5, 5)), change


@pytest.mark.parametrize(
    "changes",
    [dict(lr=np.float32(1e-3)), dict(discount=np.float32(0.9)), dict(buffer_size=np.int64(5000))],
    ids=["lr-float32", "discount-float32", "buffer_size-int64"],
)
def test_numpy_scalars_are_accepted_like_python_numbers(changes):
    config = Config(**changes)
    ((field, value),) = changes.items()
    assert getattr(config, field) == value


# --------------------------------------------------------------------------- fields from text and files


@pytest.mark.parametrize(
    ("field", "value", "expected"),
    [
        ("total_steps", "1e4", 10_000),
        ("total_steps", "10_000", 10_000),
        ("total_steps", 2_000.0, 2_000),
        ("lr", "3e-4", 3e-4),
        ("lr", 1, 1.0),
        ("hidden", "64,64", (64, 64)),
        ("hidden", "64x64", (64, 64)),
        ("hidden", "[32, 16]", (32, 16)),
        ("hidden", [8], (8,)),
        ("hidden", 5, (5,)),
        ("hidden", "none", ()),
        ("map", "paper-5x5", "paper-5x5"),
    ],
)
def test_coerce_types_text_and_file_values_by_the_field(field, value, expected):
    from jaxplan.config_io import coerce

    got = coerce(field, value)
    assert got == expected and type(got) is type(expected)


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("batch_size", "1.5", "batch_size: '1.5' is not an integer; e.g. batch_size=1"),
        ("batch_size", True, "batch_size: True is not an integer"),
        ("lr", "fast", "lr: 'fast' is not a number; e.g. lr=3e-4"),
        ("hidden", "a,b", "hidden: 'a,b' is not a list of integers; e.g. hidden=64,64"),
        ("map", 3, "map: 3 is not a string"),
        ("lrr", 1, "lrr: unknown config key; did you mean lr?"),
    ],
)
def test_coerce_errors_name_the_field_the_value_and_an_example(field, value, message):
    from jaxplan.config_io import coerce

    with pytest.raises(ValueError) as info:
        coerce(field, value)
    assert str(info.value).startswith(message)


def test_build_layers_preset_file_map_and_sets(tmp_path):
    from jaxplan.config_io import build

    spec = tmp_path / "c.toml"
    spec.write_text('algorithm = "double"\nlr = 0.002\nhidden = [32]\nbatch_size = "16"\n')
    config = build(None, "paper", "tutorial-4x4", spec, ["lr=5e-3", "hidden=8,8"])
    assert config == preset("double", "paper", map="tutorial-4x4", lr=5e-3, hidden=(8, 8), batch_size=16)
    assert build("dqn", sets=["algorithm=tabular"]).algorithm == "tabular"  # --set wins over the flag
    for bad, message in (({"sets": ["lr"]}, "--set: 'lr' is not key=value"), ({"preset_name": "fast"}, "preset:")):
        with pytest.raises(ValueError, match=message):
            build(**bad)


def test_read_table_reads_json_and_toml_and_refuses_the_rest(tmp_path):
    from jaxplan.config_io import read_table

    (tmp_path / "a.json").write_text('{"seeds": 2}')
    (tmp_path / "b.toml").write_text("seeds = 3\n")
    assert read_table(tmp_path / "a.json", "x") == {"seeds": 2} and read_table(tmp_path / "b.toml", "x") == {"seeds": 3}
    cases = {
        "c.yaml": ("seeds: 2", "a .toml or .json file"),
        "d.json": ("[1]", "top level"),
        "e.toml": ("a = [", "TOML"),
    }
    for name, (text, message) in cases.items():
        (tmp_path / name).write_text(text)
        with pytest.raises(ValueError, match=message) as info:
            read_table(tmp_path / name, "--spec")
        assert str(info.value).startswith("--spec:") and "\n" not in str(info.value)
    with pytest.raises(ValueError, match="cannot read"):
        read_table(tmp_path / "missing.json", "config")


def test_fit_total_steps_keeps_whole_rows_after_the_prefill():
    from jaxplan.presets import fit_total_steps

    assert fit_total_steps(5_050, 1_000, 200) == 5_000
    assert fit_total_steps(1_001, 1_000, 200) == 1_200  # at least one row
    assert fit_total_steps(25_000, 1_000, 1_000) == 25_000


# --------------------------------------------------------------------------- the default preset's budget

# A snake: 9 right, 2 down, 9 left, 2 down, 9 right = 31 moves from S to G; 31 free cells
# (S included); the farthest free cell from G is S itself.
SNAKE = "S.........\n#########.\n..........\n.#########\n.........G"


def test_budget_rule_on_hand_made_maps():
    from jaxplan.presets import map_budget

    # 400 * 31**2 = 384,400 env steps -> the tier 25k * 2**4 = 400k, rows of 16k after 1k of prefill;
    # gamma = sqrt(30 / 32) = 0.968; 2 * 31 free cells < 100: the time limit stays 100.
    assert map_budget(SNAKE) == dict(
        total_steps=401_000, eps_decay_steps=160_000, discount=0.968, max_steps=100, log_every=16_000
    )
    # a 7-move corridor: 400 * 49 < 25k -> the smallest tier; gamma sqrt(6/8) = 0.866 -> clamped to 0.9
    assert map_budget("S......G") == dict(
        total_steps=25_000, eps_decay_steps=10_000, discount=0.9, max_steps=100, log_every=1_000
    )
    # a wide open 16x16 room, G at (0, 2) two moves from S: the smallest tier, but the farthest
    # cell (15, 15) is 15 + 13 = 28 moves away (gamma sqrt(27/29) = 0.965) and 255 free cells
    # (all but G) give episodes of 2 * 255 = 510 steps
    room = [["."] * 16 for _ in range(16)]
    room[0][0], room[0][2] = "S", "G"
    budget = map_budget("\n".join("".join(r) for r in room))
    assert (budget["total_steps"], budget["discount"], budget["max_steps"]) == (25_000, 0.965, 510)
    assert map_budget("random-8x8") == {} and map_budget("no such map") == {}


def test_default_preset_takes_the_budget_from_the_map_and_user_fields_win():
    snake = preset("dqn", "default", map=SNAKE)
    assert (snake.total_steps, snake.log_every, snake.discount, snake.eps_decay_steps) == (
        401_000,
        16_000,
        0.968,
        160_000,
    )
    # the paper's and the tutorial's maps keep the preset's old fixed budget exactly
    for name in ("paper-5x5", "tutorial-4x4"):
        c = preset("double_dueling", "default", map=name)
        assert (c.total_steps, c.log_every, c.discount, c.eps_decay_steps, c.max_steps) == (
            25_000,
            1_000,
            0.9,
            10_000,
            100,
        )
    mine = preset("dqn", "default", map=SNAKE, total_steps=51_000, discount=0.99)
    assert (mine.total_steps, mine.log_every, mine.eps_decay_steps, mine.discount) == (51_000, 1_000, 10_000, 0.99)
    assert preset("dqn", "default", map=SNAKE, total_steps=51_000).discount == 0.968  # still the map's
    assert preset("dqn", "paper", map=SNAKE).total_steps == 20_200, "the paper preset is the paper's, on any map"
    assert preset("tabular", "default", map=SNAKE).total_steps == 400_001  # its own prefill of 1 step


@pytest.mark.parametrize("value", [0, -1, 1001, 2.5, True, "3"])
def test_n_step_is_a_count_up_to_the_maximum(value):
    with pytest.raises(ValueError, match=r"n_step: .*rule: an integer in \[1, 1000\]; fix: e.g. n_step=1"):
        Config(n_step=value)


def test_n_step_fits_in_the_buffer():
    with pytest.raises(ValueError, match="n_step: 20 > buffer_size 16; rule: an n-step return fits in the buffer"):
        Config(n_step=20, buffer_size=16, batch_size=16)
    assert Config(n_step=16, buffer_size=16, batch_size=16).n_step == 16


@pytest.mark.parametrize("field", ["priority_alpha", "priority_beta"])
@pytest.mark.parametrize("value", [-0.1, 1.5, math.nan, True])
def test_priority_exponents_are_in_the_unit_interval(field, value):
    with pytest.raises(ValueError, match=f"{field}: .*rule: 0 <= {field} <= 1"):
        Config(prioritized=True, **{field: value})


@pytest.mark.parametrize("value", ["yes", 1, None])
def test_prioritized_is_a_bool(value):
    with pytest.raises(ValueError, match="prioritized: .*rule: true or false"):
        Config(prioritized=value)


# --------------------------------------------------------------------------- C51, noisy layers, rainbow


def test_the_c51_support_must_cover_the_discounted_returns():
    """The paper's rewards (+1 goal, -1 hazard, nothing else) give returns in [-1, 1] at any discount."""
    assert value_range(0.9) == (-1.0, 1.0) and value_range(1.0) == (-1.0, 1.0)
    # the hazard's step -0.1 - 1; endless steps -0.1 / 0.1; the goal's step 1 - 0.1
    assert value_range(0.9, reward_step=-0.1) == pytest.approx((-1.1, 0.9))
    assert value_range(0.5, reward_bump=-1.0, reward_hazard=-0.5) == (-2.0, 1.0)
    assert value_range(1.0, reward_step=-0.1)[0] == -math.inf
    with pytest.raises(ValueError, match=r"v_min: -0.5 does not reach the lowest discounted return -1 .*fix: v_min=-1"):
        Config(distributional=True, v_min=-0.5)
    with pytest.raises(ValueError, match=r"v_max: 0.0 <= v_min 0.0; rule: v_min < v_max; fix: v_max=1"):
        Config(distributional=True, v_min=0.0, v_max=0.0)
    assert Config(v_min=0.0).v_min == 0.0, "unused without the C51 head"
    assert Config(distributional=True, v_min=-10.0, v_max=10.0).v_max == 10.0


@pytest.mark.parametrize("value", [1, 0, 1002, 2.0, True])
def test_num_atoms_is_a_count_from_two(value):
    with pytest.raises(ValueError, match=r"num_atoms: .*rule: an integer in \[2, 1001\]"):
        Config(num_atoms=value)


@pytest.mark.parametrize(("field", "value"), [("noisy_sigma", 0.0), ("noisy_sigma", math.inf), ("noisy", "yes")])
def test_noisy_settings_are_checked(field, value):
    with pytest.raises(ValueError, match=f"{field}: "):
        Config(**{field: value})


@pytest.mark.parametrize("field", ["distributional", "noisy"])
def test_the_heads_are_for_the_mlp_and_the_cnn(field):
    with pytest.raises(ValueError, match=f"{field}: true with network 'vin'; rule: .* network mlp or cnn"):
        Config(network="vin", obs_mode="grid", **{field: True})
    assert getattr(Config(network="cnn", obs_mode="grid", **{field: True}), field)


def test_the_rainbow_preset_is_the_default_with_every_component():
    rainbow, default = preset("double_dueling", "rainbow", map="maze-10x10"), preset("double_dueling", map="maze-10x10")
    on = {"n_step": 3, "prioritized": True, "distributional": True, "noisy": True}
    assert {k: getattr(rainbow, k) for k in on} == on
    assert (
        rainbow.replace(n_step=1, prioritized=False, distributional=False, noisy=False) == default
    )  # the map budget too
    assert preset("dqn", "rainbow").algorithm == "dqn" and preset("dqn", "rainbow").distributional


def test_a_run_whose_rewards_leave_the_support_is_refused_before_compiling(monkeypatch):
    from jaxplan.env import make_params
    from jaxplan.training import driver

    monkeypatch.setattr(driver, "train_one_shot", lambda *a, **k: pytest.fail("compiled"))
    config = preset("dqn", "default", map="corridor-1x4", distributional=True)
    shaped = make_params("corridor-1x4", reward_bump=-0.5)  # endless bumps: -0.5 / (1 - 0.9) = -5
    with pytest.raises(ValueError, match=r"v_min, v_max: \[-1, 1\] does not cover .* \[-5, 1\].*fix: v_min=-5 v_max=1"):
        driver.train(config, seeds=2, env_params=shaped)
    endless = make_params("corridor-1x4", reward_step=-0.1)
    with pytest.raises(ValueError, match="discount: 1 with a reward on every step"):
        driver.train(config.replace(discount=1.0), seeds=2, env_params=endless)
