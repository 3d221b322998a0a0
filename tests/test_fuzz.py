"""Property-based tests (hypothesis): GPPolicy on hostile inputs, and the recipe configs through the factories.

Every call on clean inputs succeeds with a finite result (or is refused for a reason the policy's state explains:
no data to fit yet, predictions beyond the query's dtype); a call on bad inputs ends in a finite result or a
``ValueError``/``TypeError`` naming the bad argument and what is wrong with it; never an uncaught error from
torch's internals or a silent nan/inf in ``loc``/``scale``. The examples are derandomized
(reproducible), and sized for the whole file to run in well under a minute on 2 busy cores.
"""
from __future__ import annotations

import copy
import math
import warnings

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from tensordict import TensorDict

from builders import QUIET, recipe_cfg
from torchrl_devdagger import factories as F
from torchrl_devdagger.config import EvaluationConfig, ProtocolConfig, RecipeConfig
from torchrl_devdagger.modules import GPPolicy

SETTINGS = dict(deadline=None, derandomize=True, database=None, suppress_health_check=list(HealthCheck))
DTYPES = (torch.float16, torch.float32, torch.float64, torch.int32, torch.int64, torch.bool)
QUERY_DTYPES = (torch.float16, torch.float16, torch.float32, torch.float32, torch.float64, torch.int64, torch.bool)
EXPONENTS = (0, 0, 0, 1, 3, 10, 30, -10, -30, 38, 100, 200, -200)  # of the values' scale: 1e30, 1e-30, beyond float32


@pytest.fixture(autouse=True)
def _quiet():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # GPFitWarning on hopeless data is part of the contract, not a failure
        yield


# ------------------------------------------------------------------ GPPolicy inputs
@st.composite
def tensors(draw, n: int, dim: int, *, bad_shapes: bool = True, dtypes=DTYPES):
    """``(tensor, problem)``: ``[n, dim]`` tensors of any dtype and scale, sometimes misshapen, with constant columns
    and nan/inf; ``problem`` is what is wrong with the tensor (a tuple of ``"shape"``, ``"non-finite"``), None for a clean one."""
    kinds = ["ok"] * 5 + (["1d", "3d", "scalar", "wrong_last"] if bad_shapes else [])
    kind = draw(st.sampled_from(kinds))
    shape = {
        "ok": (n, dim), "1d": (n,), "3d": (n, dim, 2), "scalar": (),
        "wrong_last": (n, max(0, dim + draw(st.sampled_from([-1, 1, 2])))),
    }[kind]
    dtype = draw(st.sampled_from(dtypes))
    scale = 10.0 ** draw(st.sampled_from(EXPONENTS))
    generator = torch.Generator().manual_seed(draw(st.integers(0, 2**16)))
    x = torch.randn(shape, generator=generator, dtype=torch.float64) * scale
    if x.ndim == 2 and x.shape[1] > 0 and draw(st.booleans()):
        x[:, 0] = 3.0 * scale  # a constant column
    special = draw(st.sampled_from([None] * 6 + [math.nan, math.inf, -math.inf]))
    if special is not None and x.numel():
        x.view(-1)[draw(st.integers(0, x.numel() - 1))] = special
    if dtype.is_floating_point:
        value = x.to(dtype)
    elif dtype == torch.bool:
        value = x > 0
    else:
        value = torch.nan_to_num(x, nan=0.0, posinf=0.0, neginf=0.0).clamp(-(2**31) + 1, 2**31 - 1).to(dtype)
    problems = ("shape",) if kind != "ok" else ()
    if value.is_floating_point() and not torch.isfinite(value).all():  # a nan/inf drawn, or a scale beyond the dtype
        problems += ("non-finite",)
    return value, problems or None


# How a refusal says what is wrong, per problem.
SAYS = {"shape": ("shape", "scalar"), "non-finite": ("non-finite",), "overflow": ("overflow",), "magnitude": ("magnitude",)}
FLOAT32_MAX = torch.finfo(torch.float32).max


def _data_problems(X, x_problem, Y, y_problem) -> dict[str, tuple[str, ...]]:
    """What is wrong with ``set_data``/``extend``'s ``(X, Y)``: the drawn problems, and values the policy cannot hold
    (observations beyond its float32 storage, targets beyond what float64 can square)."""
    problems = {}
    x_problem = tuple(x_problem or ())
    if X.is_floating_point() and X.numel() and X.double().abs().max() > FLOAT32_MAX:
        x_problem += ("overflow",)
    if x_problem:
        problems["X"] = x_problem
    y_problem = tuple(y_problem or ())  # a misshapen Y may be too large as well: the policy may name either
    if Y.numel() and Y.double().abs().max() > 1e150:
        y_problem += ("magnitude",)
    if y_problem:
        problems["Y"] = y_problem
    return problems


def _attempt(fn, problems: dict[str, tuple[str, ...]], allowed: tuple[type, str] | None = None):
    """``(result, None)`` or ``(None, error)``.

    ``problems``: what is wrong with the call's inputs (argument as the messages name it -> keys of ``SAYS``; a
    message naming any one will do), empty for a clean call. A clean call must succeed, but for ``allowed``:
    ``(error type, message part)``, a refusal the policy's state explains. A bad call may succeed (a caller checks
    the result) or raise a ``ValueError`` or ``TypeError`` whose message names a bad argument and what is wrong
    with it; any other error propagates.
    """
    try:
        return fn(), None
    except (ValueError, TypeError, RuntimeError) as err:
        message = str(err)
        if allowed is not None and isinstance(err, allowed[0]) and allowed[1] in message:
            return None, err
        if not problems:
            raise AssertionError(f"a call on clean inputs raised {type(err).__name__}: {message}") from err
        if isinstance(err, RuntimeError):
            raise
        assert any(name in message and any(word in message for problem in named for word in SAYS[problem])
                   for name, named in problems.items()), (
            f"the message does not name what is wrong ({problems}): {message}")
        return None, err


def _fit(policy):
    """``policy.fit()``: it must succeed, or be refused for want of data."""
    return _attempt(policy.fit, {}, allowed=(RuntimeError, "no training data") if policy.n_data == 0 else None)


def _too_big_for(x: torch.Tensor) -> tuple[type, str] | None:
    """A prediction's allowed refusal: its values (in the targets' units) may not fit in a low-precision output dtype."""
    dtype = x.dtype if x.is_floating_point() else torch.get_default_dtype()
    return None if dtype == torch.float64 else (ValueError, f"do not fit in {dtype}")


def _check_prediction(policy: GPPolicy, x: torch.Tensor, loc, scale, latent) -> None:
    batch = tuple(x.shape[:-1])
    for name, value in (("loc", loc), ("scale", scale), ("latent_scale", latent)):
        assert tuple(value.shape) == (*batch, policy.action_dim), (name, value.shape, x.shape)
        assert torch.isfinite(value).all(), f"silent non-finite {name}: {value}"
    assert (scale >= 0).all() and (latent >= 0).all()  # a std of 1e-100 underflows to 0 in float32: still finite
    if loc.dtype == torch.float64:
        assert (scale > 0).all()
    assert loc.dtype == (x.dtype if x.is_floating_point() else torch.get_default_dtype())


@pytest.mark.slow
@settings(max_examples=100, **SETTINGS)
@given(data=st.data())
def test_gp_policy_calls_end_finite_or_in_a_clear_error(data):
    torch.manual_seed(0)
    d, m = data.draw(st.integers(1, 4), "input_dim"), data.draw(st.integers(1, 2), "action_dim")
    mean = data.draw(st.sampled_from(["constant", "linear"]), "mean")
    n = data.draw(st.sampled_from([0, 1, 2, 7, 25]), "n")
    policy = GPPolicy(d, m, mean=mean, capacity=40, fit_iterations=15, warm_fit_iterations=5)
    (X, x_problem), (Y, y_problem) = data.draw(tensors(n, d), "X"), data.draw(tensors(n, m), "Y")
    if m == 1 and Y.ndim == 2 and Y.shape[1] == 1 and data.draw(st.booleans(), "flat Y"):
        Y = Y[:, 0]  # [n] targets for one action dim: as clean as [n, 1]
    _attempt(lambda: policy.set_data(X, Y), _data_problems(X, x_problem, Y, y_problem))
    _fit(policy)
    for step in range(2):
        query, problem = data.draw(tensors(data.draw(st.sampled_from([0, 1, 5]), "queries"), d, dtypes=QUERY_DTYPES), "query")
        if query.ndim == 2 and data.draw(st.booleans(), "extra batch dim"):
            query = query.reshape(1, *query.shape)
        out, _ = _attempt(lambda: policy.predict(query), {"'x'": problem} if problem else {}, allowed=_too_big_for(query))
        if out is not None:
            _check_prediction(policy, query, *out)
        if query.ndim >= 1:
            td = TensorDict(observation=query, batch_size=query.shape[:-1])
            out, _ = _attempt(lambda: policy(td), {"'observation'": problem} if problem else {}, allowed=_too_big_for(query))
            if out is not None:
                _check_prediction(policy, query, out["loc"], out["scale"], out["latent_scale"])
                assert torch.isfinite(out["prior_std"]).all()
        k = data.draw(st.sampled_from([0, 1, 4]), "extend rows")
        (X2, x_problem), (Y2, y_problem) = data.draw(tensors(k, d), "X2"), data.draw(tensors(k, m), "Y2")
        _attempt(lambda: policy.extend(X2, Y2), _data_problems(X2, x_problem, Y2, y_problem))
        _fit(policy)
    # whatever happened, the policy still answers a clean query (float64: its targets may exceed float32)
    clean = torch.randn(3, d, dtype=torch.float64)
    _check_prediction(policy, clean, *policy.predict(clean))


@settings(max_examples=40, **SETTINGS)
@given(
    ex=st.sampled_from([-30, -11, -5, 0, 5, 30, 100, 200]),
    ey=st.sampled_from([-100, -30, -11, 0, 11, 30, 100, 140, 160, 300]),
    n=st.integers(3, 20),
    d=st.integers(1, 3),
    mean=st.sampled_from(["constant", "linear"]),
    seed=st.integers(0, 1000),
)
@pytest.mark.slow
def test_fits_on_huge_and_tiny_scales_are_finite_and_scale_free_or_refused(ex, ey, n, d, mean, seed):
    generator = torch.Generator().manual_seed(seed)
    X = torch.randn(n, d, generator=generator, dtype=torch.float64)
    Y = torch.sin(2 * X[:, :1]) + 0.1 * torch.randn(n, 1, generator=generator, dtype=torch.float64)
    query = torch.randn(6, d, generator=generator, dtype=torch.float64)
    sx, sy = 10.0**ex, 10.0**ey
    policy = GPPolicy(d, 1, mean=mean, obs_dtype=torch.float64, fit_iterations=30)
    if ex > 150 or ey > 150:  # beyond what float64 can square: refused, naming the magnitude
        with pytest.raises(ValueError, match=r"magnitude up to .*rescale"):
            policy.set_data(X * sx, Y * sy)
        return
    policy.set_data(X * sx, Y * sy)
    assert policy.fit().success
    loc, scale, latent = policy.predict(query * sx)
    _check_prediction(policy, query, loc, scale, latent)
    if ex >= -11:  # inputs with a spread below 1e-12 count as constant (documented); above, the GP is scale-free
        reference = GPPolicy(d, 1, mean=mean, obs_dtype=torch.float64, fit_iterations=30)
        reference.set_data(X, Y)
        reference.fit()
        expected = torch.stack(reference.predict(query))
        got = torch.stack((loc, scale, latent)) / sy
        torch.testing.assert_close(got, expected, rtol=1e-4, atol=1e-4 * float(expected[1].abs().max()))
    # float32 observations: the outputs follow their dtype, or the call says why they cannot
    query32 = (query * sx).float()
    overflow = not torch.isfinite(query32).all()
    out, err = _attempt(lambda: policy.predict(query32), {"'x'": ("non-finite",)} if overflow else {},
                        allowed=(ValueError, "do not fit in torch.float32") if sy > 1e50 else None)
    if overflow:  # the inputs themselves overflow float32
        assert isinstance(err, ValueError) and "non-finite" in str(err)
    elif sy > 1e50:  # the predictions (in the targets' units) do not fit in float32
        assert isinstance(err, ValueError) and "do not fit in torch.float32" in str(err)
    else:
        assert err is None, err
        _check_prediction(policy, query32, *out)


@settings(max_examples=30, **SETTINGS)
@given(
    ey=st.sampled_from([0, 3, 4, 5, 10, 30, 38, 39, 100]),
    dtype=st.sampled_from([torch.float16, torch.bfloat16, torch.float32]),
    n=st.integers(1, 12),
    seed=st.integers(0, 1000),
)
def test_low_precision_outputs_never_overflow_silently(ey, dtype, n, seed):
    generator = torch.Generator().manual_seed(seed)
    X = torch.randn(n, 2, generator=generator)
    policy = GPPolicy(2, 1, fit_iterations=20)
    policy.set_data(X, 10.0**ey * (1 + torch.rand(n, generator=generator, dtype=torch.float64)))
    policy.fit()
    query = torch.randn(4, 2, generator=generator).to(dtype)
    fits = 10.0**ey < 0.5 * torch.finfo(dtype).max  # the mean is 10**ey..2*10**ey
    out, err = _attempt(lambda: policy(TensorDict(observation=query, batch_size=[4])), {},
                        allowed=None if fits else (ValueError, f"do not fit in {dtype}"))
    if 2 * 10.0**ey > torch.finfo(dtype).max:  # the mean is 10**ey..2*10**ey: it cannot fit in the dtype
        assert isinstance(err, ValueError) and f"do not fit in {dtype}" in str(err)
    elif 10.0**ey < 0.5 * torch.finfo(dtype).max:
        assert err is None, err
        _check_prediction(policy, query, out["loc"], out["scale"], out["latent_scale"])


def test_gp_policy_refusals_name_the_problem():
    policy = GPPolicy(2, 1)
    with pytest.raises(ValueError, match="scalar"):
        policy.predict(torch.tensor(1.0))
    with pytest.raises(ValueError, match="overflow the stored observation dtype torch.float32"):
        policy.set_data(torch.full((3, 2), 1e39, dtype=torch.float64), torch.zeros(3))
    with pytest.raises(ValueError, match=r"Y has values of magnitude up to 1e\+200"):
        policy.set_data(torch.zeros(3, 2), torch.full((3,), 1e200, dtype=torch.float64))
    with pytest.raises(ValueError, match="X must be real"):
        policy.set_data(torch.zeros(3, 2, dtype=torch.complex64), torch.zeros(3))
    generator = torch.Generator().manual_seed(0)
    policy.set_data(torch.randn(5, 2, generator=generator), 2e5 + 1e4 * torch.randn(5, generator=generator))  # ~2e5 > 65504
    policy.fit()
    with pytest.raises(ValueError, match="do not fit in torch.float16"):
        policy.predict(torch.zeros(1, 2, dtype=torch.float16))
    assert torch.isfinite(policy.predict(torch.zeros(1, 2))[0]).all()
    with pytest.raises(ValueError, match=r"GPPolicy\(capacity=1000000000000\): cannot allocate"):
        GPPolicy(2, 1, capacity=10**12)
    with pytest.raises(ValueError, match="initial lengthscales must lie strictly between"):
        GPPolicy(2, 1, initial_lengthscale=500.0, lengthscale_lower_bound=1.0, lengthscale_upper_bound=100.0)


# ------------------------------------------------------------------ recipe configs
GROUPS = ("collector", "gate", "novice", "dataset", "env", "evaluation", "protocol", "expert")
BASES = {
    "gp": [],
    "gp_paper": ["novice=gp_paper", "gate=uncertainty_paper", "protocol=paper"],
    "mlp": ["novice=mlp", "gate=beta_mixture"],
    "ensemble": ["novice=ensemble", "gate=quantile"],
    "random": ["gate=random"],
    # a small visual novice: 16x16 frames, a 50-point GP (its buffers are allocated in full), a 20-step run
    "pixels": ["env.from_pixels=true", "env.frame_size=16", "novice.pixels.capacity=50", "encoder.blocks=2",
               "collector.total_frames=20", "collector.refit_every=10"],
}
# Fields left out: (none) -- every field of these groups ends in a pass or a clear error in the functions below;
# whole groups of the wrong type are test_recipe_config_groups_of_the_wrong_type_are_refused_by_name.
EXCLUDED: set[tuple[str, str]] = set()


@pytest.fixture(scope="module")
def bases():
    configs = {name: recipe_cfg(*overrides, base=QUIET) for name, overrides in BASES.items()}
    for cfg in configs.values():
        _build(cfg)  # each base passes as it is
    return configs


def _fields(cfg):
    groups = GROUPS + (("encoder",) if cfg["env"]["from_pixels"] else ())
    fields = [(g, k) for g in groups for k in cfg[g] if k != "pixels" and (g, k) not in EXCLUDED]
    return fields + [(g, "unknown_field") for g in groups]


BAD_VALUES = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-3, 3),
    st.sampled_from([10**30, -(10**30), 2**63, 10**12]),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from(["", "abc", "null", "none", "true", "1", "gp", "paper", "always", "bc_demo", "drop_oldest"]),
    st.lists(st.one_of(st.integers(-2, 3), st.sampled_from(["a", None, 0.5])), max_size=3),
    st.dictionaries(st.sampled_from(["a", "name"]), st.integers(-1, 1), max_size=2),
)


def _build(cfg):
    """The config checks and every factory a run calls before collecting (no env is built)."""
    run = RecipeConfig.from_dict(cfg)
    F.make_gate(run.gate, seed=0)
    learner = F.make_learner(run.novice, env=run.env, encoder=run.encoder)
    F.make_dataset(run.dataset, total_frames=run.total_frames, learner=learner, labels_between_refits=run.refit_every)


@pytest.mark.slow
@settings(max_examples=800, **SETTINGS)
@given(data=st.data())
def test_config_fields_pass_or_fail_naming_the_field(bases, data):
    torch.manual_seed(0)
    base = data.draw(st.sampled_from(sorted(bases)), "base")
    cfg = copy.deepcopy(bases[base])
    changed = []
    for _ in range(data.draw(st.integers(1, 2), "fields")):
        group, key = data.draw(st.sampled_from(_fields(cfg)), "field")
        cfg[group][key] = data.draw(BAD_VALUES, f"{group}.{key}")
        changed.append((group, key))
    try:
        _build(cfg)
    except (ValueError, TypeError) as err:
        assert any(key in str(err) for _, key in changed), f"{changed}: the message does not name the field: {err}"


@pytest.mark.parametrize("value", ["abc", 5, [1, 2]])
def test_config_groups_of_the_wrong_type_are_refused_by_name(value):
    calls = {
        "protocol": lambda v: ProtocolConfig.from_dict(v),
        "gate": lambda v: F.make_gate(v, seed=0),
        "novice": lambda v: F.make_learner(v),
        "dataset": lambda v: F.make_dataset(v, total_frames=100),
        "evaluation": lambda v: EvaluationConfig.from_dict(v),
        "encoder": lambda v: F.make_learner({"pixels": {"capacity": 10}}, env={"from_pixels": True, "frame_size": 16},
                                            encoder=v),
    }
    for group, call in calls.items():
        with pytest.raises(ValueError, match=rf"^{group}=.*the {group} group is a mapping"):
            call(value)


@pytest.mark.parametrize("value", ["abc", 5, [1, 2]])
@pytest.mark.parametrize("group", ["collector", "gate", "novice", "env", "expert", "encoder"])
def test_recipe_config_groups_of_the_wrong_type_are_refused_by_name(bases, group, value):
    cfg = copy.deepcopy(bases["pixels"])
    cfg[group] = value
    with pytest.raises(ValueError, match=rf"^{group}=.*the {group} group is a mapping"):
        RecipeConfig.from_dict(cfg)


@pytest.mark.parametrize(
    "group,key,value,message",
    [
        ("env", "from_pixels", "false", r"env.from_pixels='false' is not allowed: it must be true or false"),
        ("env", "frames", 10**12, r"env.frames=1000000000000 is not allowed"),
        ("collector", "execute_expert", "false", r"collector.execute_expert='false'"),
        ("collector", "random_action_prob", "abc", r"collector.random_action_prob"),
        ("collector", "random_action_prob", [1], r"collector.random_action_prob"),
        ("expert", "retries", -1, r"expert.retries"),
    ],
)
def test_recipe_config_values_a_bool_or_float_call_would_misread_are_refused(bases, group, key, value, message):
    cfg = copy.deepcopy(bases["pixels"])
    cfg[group][key] = value
    with pytest.raises(ValueError, match=message):
        RecipeConfig.from_dict(cfg)


def test_config_values_that_would_exhaust_memory_are_refused():
    with pytest.raises(ValueError, match=r"novice.capacity=1000000000000 is not allowed"):
        F.make_learner({"capacity": 10**12})
    with pytest.raises(ValueError, match=r"novice.num_cells\[0\]=100000 is not allowed"):
        F.make_learner({"kind": "mlp", "num_cells": [100_000]})
    with pytest.raises(ValueError, match=r"encoder.blocks=10000000000 is not allowed.*\[1, 4\]"):
        F.make_learner({}, env={"from_pixels": True, "frame_size": 16}, encoder={"blocks": 10**10})
    with pytest.raises(ValueError, match=r"env.frames=1000000000000 is not allowed"):
        F.make_learner({}, env={"from_pixels": True, "frames": 10**12})
    with pytest.raises(ValueError, match=r"GiB of GP buffers.*novice.pixels.capacity"):
        F.make_learner({"pixels": {"capacity": 10**6}}, env={"from_pixels": True, "frame_size": 64})
    # a cap above the run's steps is lowered to them (the storage is allocated in full)
    assert F.make_dataset({"max_size": 10**30}, total_frames=500).max_size == 500
    with pytest.raises(ValueError, match=r"novice.mirror='false' is not allowed: it must be true or false"):
        F.make_learner({"mirror": "false"})
