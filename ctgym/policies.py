"""Policy specs: the one place a policy named on the command line becomes the policy that plays.

A spec is a registered baseline name, optionally with parameters after colons, or a trained
agent:

| spec | policy |
| --- | --- |
| ``inverse-power`` | the paper's sampler, disc radius ``r`` and exponent ``s`` from the config's ``sphere`` section |
| ``inverse-power:r=5:s=20`` | the same with ``r`` (deg) and ``s`` given; ``r`` becomes the episode's ``sphere.r_deg`` |
| ``inverse-power:stop=0.001`` | the sampler, stopping once 10 images gain under 0.001 (``StoppingRule``) |
| ``max-absorption`` (``:r=5:s=20``) | the sampler with its weights inverted (``x^s``): the highest scores first |
| ``whole-sphere`` (``:nside=N``) | the whole-sphere tour; Nside by default :func:`tour_nside` of the config |
| ``random`` | uniform draws without replacement |
| ``circular`` (``:n_views=N:tilt_deg=T``) | one great circle |
| ``greedy`` | the lowest known score |
| ``ppo:PATH`` | a trained agent saved by ``ctgym train`` (``ctgym.agents.load``): a ``.zip`` or its run folder |

Parameters come in any order, each at most once, within the range :func:`parameter_range` gives;
the canonical spec (:attr:`PolicySpec.text`, which the CSV and reports name) lists them in the
order of ``PARAMETERS``. An agent's record holds its file's SHA-256 and trained steps. A spec
with ``stop`` gives its episode the env's stop action (:meth:`PolicySpec.overrides`); the rule
reads the loop's ``quality_ref`` from the env's ``info``, which the drivers hand to
``policy.observe`` after ``reset`` and each ``step``.

``ctgym run``, ``ctgym benchmark`` and the tests build every policy through :func:`build_policy`
and record :func:`describe_policy` of the object that actually plays. A trained agent's spaces
are checked against the episode's config when it is built, before any episode.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np

from ctgym.errors import ConfigError

__all__ = [
    "AGENT_IDENTITY",
    "PARAMETERS",
    "PolicySpec",
    "build_policy",
    "check_policy",
    "describe_policy",
    "parameter_range",
    "parse_policy",
    "policy_names",
    "tour_nside",
]

PARAMETERS: dict[str, dict[str, str]] = {
    "inverse-power": {"r": "r_deg", "s": "s", "stop": "stop"},
    "max-absorption": {"r": "r_deg", "s": "s"},
    "whole-sphere": {"nside": "nside"},
    "random": {},
    "circular": {"n_views": "n_views", "tilt_deg": "tilt_deg"},
    "greedy": {},
}
"""The parameters a spec may give each registered baseline, in canonical order, and the
constructor argument (or, for the samplers, the ``sphere`` config key) each one sets."""

SAMPLERS = ("inverse-power", "max-absorption")
"""The baselines built from the config's ``sphere.r_deg`` and ``sphere.s``, which ``r`` and ``s`` override."""
SPHERE_PARAMETERS = ("r", "s")
"""The samplers' parameters that are ``sphere`` config keys (their ranges are the config's)."""

AGENT_PREFIX = "ppo:"


def policy_names() -> tuple[str, ...]:
    """The registered baseline names, then ``ppo:PATH``, as error messages list them."""
    from ctgym.baselines import POLICIES

    return (*POLICIES, AGENT_PREFIX + "PATH")


@dataclass(frozen=True)
class PolicySpec:
    """A parsed policy spec: ``name`` (a baseline's or ``"ppo"``), its ``params``, the agent's ``path``."""

    name: str
    params: dict = field(default_factory=dict)
    path: str | None = None

    @property
    def text(self) -> str:
        """The canonical spec, as the CSV and the report name the policy."""
        if self.name == "ppo":
            return AGENT_PREFIX + str(self.path)
        return ":".join([self.name, *(f"{k}={_fmt(v)}" for k, v in self.params.items())])

    @property
    def deterministic(self) -> bool:
        """The ``deterministic`` flag ``predict`` is called with: trained agents play their mode;
        the baselines draw (the sampler's mode would make it greedy)."""
        return self.name == "ppo"

    def overrides(self) -> dict:
        """Config overrides the policy implies: a sampler's ``r`` is the session's disc radius; a
        stopping rule needs the stop action; a trained agent gets the optional observation keys and
        the stop action it was trained with."""
        out = {}
        if self.name == "ppo":
            from ctgym.agents.masked import space_overrides

            out.update(space_overrides(self.path))
        if "stop" in self.params:
            out["env.stop_action"] = True
        if self.name in SAMPLERS:
            if "r" in self.params:
                out["sphere.r_deg"] = self.params["r"]
            if "s" in self.params:
                out["sphere.s"] = self.params["s"]
        return out


def _fmt(v) -> str:
    """A parameter value as the canonical spec writes it: the shortest text that reads back as
    the same number (``20.0`` -> ``20``, ``7.25`` -> ``7.25``)."""
    if isinstance(v, float):
        text = repr(v)
        return text[:-2] if text.endswith(".0") else text
    return str(v)


def parameter_range(name: str, key: str):
    """The ``ctgym.baselines.Param`` (type and range) of parameter ``key`` of baseline ``name``:
    for the samplers' ``r`` and ``s`` that of the config key it sets (``sphere.r_deg``,
    ``sphere.s``), for the others (the sampler's ``stop`` too) that of the constructor argument."""
    from ctgym.baselines import POLICIES
    from ctgym.baselines.base import Param
    from ctgym.config import SphereConfig

    arg = PARAMETERS[name][key]
    if name in SAMPLERS and key in SPHERE_PARAMETERS:
        return Param.of_field(float, SphereConfig, arg)
    return POLICIES[name].PARAMS[arg]


def parse_policy(text: str) -> PolicySpec:
    """Parse a spec (see the module doc) into its canonical form: parameters in the order of
    ``PARAMETERS``, numbers as :func:`_fmt` writes them, an agent's path normalised.

    Raises:
        ConfigError: an unknown name or parameter, a repeated parameter, a value of the wrong
            type, out of its range or not finite, a missing agent file; the message lists what
            is allowed.
    """
    from ctgym.baselines import POLICIES

    if not isinstance(text, str) or not text.strip():
        raise ConfigError(f"policy spec must be a non-empty string, got {text!r}; allowed: {', '.join(policy_names())}")
    text = text.strip()
    if text.startswith(AGENT_PREFIX):
        from ctgym.agents.masked import resolve_model_path

        path = text[len(AGENT_PREFIX) :]
        try:
            resolve_model_path(path)
        except ConfigError:
            raise ConfigError(
                f"policy {text!r}: no trained agent file {path!r} (ppo:PATH names a .zip saved by ctgym train, or its "
                "run folder holding model.zip)"
            ) from None
        return PolicySpec("ppo", {}, os.path.normpath(path))
    name, *items = text.split(":")
    if name not in POLICIES:
        raise ConfigError(f"unknown policy {name!r}; allowed: {', '.join(policy_names())}")
    allowed = PARAMETERS[name]
    given = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or key not in allowed:
            choices = ", ".join(f"{k}=" for k in allowed) or "none"
            raise ConfigError(f"policy {text!r}: bad parameter {item!r}; {name} takes {choices} (name:key=value:...)")
        if key in given:
            raise ConfigError(f"policy {text!r}: {key} is given twice; give each parameter once")
        param = parameter_range(name, key)
        try:
            number = param.kind(value)
        except ValueError:
            kind = "an int" if param.kind is int else "a float"
            raise ConfigError(f"policy {text!r}: {key}={value!r} is not {kind}") from None
        if not param.contains(number):
            raise ConfigError(f"policy {text!r}: {key} must be {param.allowed()}, got {value}")
        given[key] = param.kind(number)
    return PolicySpec(name, {k: given[k] for k in allowed if k in given})


def tour_nside(config) -> int:
    """Nside of the whole-sphere tour for a config: the paper's ratio of tour to loop sphere
    (Nside 9 against 19, 972 of 4332 directions), ``max(1, round(loop_nside * 9 / 19))``."""
    return max(1, round(config.sphere.loop_nside * 9 / 19))


def build_policy(spec: PolicySpec | str, *, config, seed: int, budget: int | None = None):
    """The policy a spec names, for an episode of ``config`` (with ``spec.overrides()`` applied).

    Args:
        spec: a ``PolicySpec`` or its text.
        config: the episode's ``Config``; the samplers take ``sphere.r_deg`` and ``sphere.s``
            from it, the whole-sphere tour its Nside (:func:`tour_nside`).
        seed: the episode seed; random baselines draw from ``default_rng([seed, 1])``.
        budget: images at which the episode ends (scout included), for the tours' even
            thinning; ``None``: the config's ``acquisition.budget``; ``0``: no thinning.

    Returns:
        An object answering ``predict`` (a ``ctgym.baselines.Policy`` or a trained agent).
    """
    from ctgym.baselines import make_policy

    spec = parse_policy(spec) if isinstance(spec, str) else spec
    if spec.name == "ppo":
        from ctgym.agents import load
        from ctgym.agents.masked import check_agent_spaces

        check_agent_spaces(spec.path, config, what=f"policy {spec.text!r}")  # before any episode
        return load(spec.path)
    budget = config.acquisition.budget if budget is None else (budget or None)
    rng = np.random.default_rng([seed, 1])
    p = spec.params
    if "stop" in p and not config.env.stop_action:
        raise ConfigError(
            f"policy {spec.text!r} stops the scan, which needs the env's stop action: set env.stop_action: true "
            "(ctgym run and the benchmark set it for such a policy)"
        )
    if spec.name in SAMPLERS:
        sampler = {"r_deg": p.get("r", config.sphere.r_deg), "s": p.get("s", config.sphere.s), "rng": rng}
        if "stop" in p:
            sampler["stop"] = p["stop"]
        return make_policy(spec.name, **sampler)
    if spec.name == "whole-sphere":
        return make_policy(spec.name, nside=p.get("nside", tour_nside(config)), budget=budget)
    if spec.name == "circular":
        return make_policy(spec.name, n_views=p.get("n_views"), tilt_deg=p.get("tilt_deg", 0.0), budget=budget)
    if spec.name == "greedy":
        return make_policy(spec.name, rng=rng)
    return make_policy(spec.name, rng=rng)


def check_policy(spec: PolicySpec | str, config) -> dict:
    """Build the policy a spec names once, for ``config`` (a ``Config``) with the spec's
    overrides, so that what is wrong with it (a parameter the config refuses, an agent file SB3
    did not save or trained for another environment) is found before any episode runs.

    Returns:
        What identifies an agent's model, ``{"sha256", "num_timesteps"}`` (as :func:`describe_policy`
        records them); ``{}`` for a baseline.

    Raises:
        ConfigError: naming the spec and what is wrong.
    """
    spec = parse_policy(spec) if isinstance(spec, str) else spec
    cfg = config.with_overrides(spec.overrides())
    policy = build_policy(spec, config=cfg, seed=0)  # an agent's spaces are checked there
    if spec.name != "ppo":
        return {}
    return {k: policy.params()[k] for k in AGENT_IDENTITY}


AGENT_IDENTITY = ("sha256", "num_timesteps")
"""The keys of a trained agent's ``params()`` that identify its model file."""


def describe_policy(policy, spec: PolicySpec | str) -> dict:
    """``{"name", "class", "params"}`` of the object that plays: the spec's canonical text, the
    class name and its :meth:`params` (JSON-able), as reports and CSV rows record it."""
    spec = parse_policy(spec) if isinstance(spec, str) else spec
    params = dict(policy.params()) if callable(getattr(policy, "params", None)) else {}
    if spec.name == "ppo":
        params = {"path": str(spec.path), **params}
    params["deterministic"] = spec.deterministic
    return {"name": spec.text, "class": type(policy).__name__, "params": params}
