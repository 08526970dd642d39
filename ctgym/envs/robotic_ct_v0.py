"""``ctgym/RoboticCT-v0``: choose the next viewing direction of a robotic CT scan."""

from __future__ import annotations

from collections.abc import Mapping
from numbers import Integral
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np

from ctgym.acquisition import AcquisitionSession
from ctgym.config import Config, load_config, torch_device
from ctgym.ct.projector import clear_plan_cache
from ctgym.dataset import MeasurementStore
from ctgym.errors import ConfigError, CtGymError, NonFiniteError, RobotError
from ctgym.memory import release_free_memory
from ctgym.observation import build_observation, env_spaces
from ctgym.robot import RobotCell
from ctgym.samples import Sample, draw_sample, get_sample, is_sample_set
from ctgym.sphere import Outcome

__all__ = ["RoboticCTEnv"]

_MEASUREMENT_CACHES = 2  # image caches of the fixed sample kept for distinct noise seeds

_KEYWORD_OVERRIDES = {
    "budget": "acquisition.budget",
    "reward": "env.reward",
    "reward_reference": "env.reward_reference",
    "motion_cost_per_s": "env.motion_cost_per_s",
    "image_cost": "env.image_cost",
    "stop_action": "env.stop_action",
    "streak_weight": "env.streak_weight",
    "invalid_action": "env.invalid_action",
    "invalid_penalty": "env.invalid_penalty",
    "max_invalid_in_row": "env.max_invalid_in_row",
    "coarse_recon_obs": "env.coarse_recon_obs",
    "distance_obs": "env.distance_obs",
    "update_every": "env.update_every",
    "scout_nside": "sphere.scout_nside",
    "loop_nside": "sphere.loop_nside",
    "r_deg": "sphere.r_deg",
    "s": "sphere.s",
    "device": "device",
}


class RoboticCTEnv(gym.Env):
    """Pick the next pose of a robotic X-ray CT acquisition.

    A Franka Panda holds the sample between a fixed source and detector. ``reset`` mounts a
    sample and runs the paper's scout scan over a coarse HEALPix sphere (every reachable
    direction imaged, calibrated, reconstructed, segmented, scored); each ``step`` picks a
    pixel of the dense sphere, and the environment moves the arm there, simulates and
    calibrates the image, updates the coarse reconstruction and re-scores every acquired pose
    (the acquisition loop of ``ctgym.acquisition``, which this class only drives).

    ## Action space
    ``Discrete(npix)``: a pixel of the dense sphere (HEALPix RING, ``npix = 12 loop_nside^2``),
    the beam direction seen from the sample. ``action_masks()`` gives the valid pixels (not
    attempted, not known unreachable); it is never all False, the episode ends first.

    With ``stop_action=True`` (config ``env.stop_action``) the space is ``Discrete(npix + 1)``:
    action ``npix`` stops the scan. It is always valid (the last entry of ``action_masks()`` is
    always True; the observation's ``action_mask`` stays the pixels'), and it ends the episode
    (``terminated``, ``info["stopped"]``) as the budget does: pending images are updated, the
    loop figures and the reward's terms are those of the images acquired, ``reward="final"``
    pays the final reconstruction of the pool. Stopping before any loop image keeps the scout.

    | invalid action (masked pixel) | ``invalid_action="penalty"`` (default) | ``"raise"`` |
    | --- | --- | --- |
    | effect | no acquisition, reward ``-invalid_penalty``, ``info["invalid_action"] = True``; truncation after ``max_invalid_in_row`` in a row | ``ValueError`` naming the pixel |

    ## Reset
    ``reset(seed=None, options=None)``; ``options`` is ``None`` or a dict with keys ``"sample"``
    (as the ``sample`` argument, this episode only) and ``"noise_seed"`` (a non-negative integer,
    this episode only; default the config's ``physics.noise_seed``, 0).

    What the seed changes: the random sample drawn when ``sample="random"`` and the robot's
    hardware faults (``robot.hardware_failure_prob``). What it does not: the images. An image's
    photon noise and the arm's pose error are a fixed function of the sample, the pose and the
    noise seed (a recorded data set, so images can be cached and shared between episodes), so
    with a fixed sample and no hardware faults seeds 0 and 1 give the same episode for the same
    actions. To draw another noise realisation, pass ``options={"noise_seed": n}`` (or set
    ``physics.noise_seed``); the same seed and noise seed reproduce an episode bit for bit.

    ## Observation space
    A ``Dict`` of float32 ``Box``es, see ``ctgym.observation``: ``score``, ``score_known``,
    ``attempted``, ``acquired``, ``failed``, ``unreachable``, ``action_mask`` over the dense
    pixels, ``budget_used`` and ``time_used`` scalars, ``recon`` (8^3) when
    ``coarse_recon_obs`` is set and ``distance`` (each pixel's angle from the arm's viewing
    direction, / pi) when ``distance_obs`` is. No NaN or sentinel ever appears: ``reset`` and ``step`` check
    every float they return (observation, reward, info) and raise ``NonFiniteError`` naming the
    key rather than return a NaN or infinity.

    ## Rewards (``reward=``), terms in ``info["reward_terms"]``
    | name | per step | notes |
    | --- | --- | --- |
    | ``"quality"`` (default) | ``q_t - q_{t-1}``, ``q`` the headline ``quality_ref`` of ``ctgym.metrics`` (``1 - RMSE / RMS(x_ref)`` against the reference reconstruction ``x_ref`` of ``ctgym.reference``, over the non-absorber sample region: the figure the benchmark ranks by) of the loop reconstruction, computed on the loop grid; ``q_{-1} = 0``; with ``reward_reference="truth"``, ``quality`` against the ground truth | sums to the loop quality after the last step; scout included in the first step |
    | ``"absorption"`` | ``-score / loop-image pixels`` of the new pose (its L0 absorption score) | the paper's objective; never positive |
    | ``"final"`` | 0, then at episode end the same ``quality`` of the final reconstruction on the final grid | sparse |
    Every reward adds the term ``"motion"``: ``-motion_cost_per_s`` times the seconds of robot
    motion of the step. With ``image_cost`` > 0 every reward adds the term ``"exposure"``:
    ``-image_cost`` for each image the step took (acquired, or imaged and refused by the
    calibration; an unreachable pose or a hardware failure takes none), so the two terms charge
    the measurement time of moves and exposures (the stop action takes no image and no motion).
    With ``streak_weight`` > 0 every reward adds the term ``"streak"``:
    ``-streak_weight (sigma_t - sigma_{t-1}) / RMS(x_ref)``, ``sigma`` the streak figure
    ``streak_ref`` of ``ctgym.metrics`` (RMS difference from ``x_ref`` in the interior and the shell
    around the absorbers, 1/mm) of the loop reconstruction, ``RMS(x_ref)`` the scale of
    ``quality_ref``, ``sigma_{-1} = 0`` (with ``reward_reference="truth"``: ``streak`` and
    ``RMS(truth)``); it sums to ``-streak_weight sigma / RMS(x_ref)`` after the last step, and is left out on grids where the
    figure is not defined. A failed pose (unreachable, hardware or calibration failure) earns no
    quality, absorption or streak term. The reward is the sum of ``info["reward_terms"]``.

    ## Updates (``update_every``)
    With ``update_every=K`` (config ``env.update_every``, default 1, the paper's loop) the loop
    reconstruction, the re-scoring, the disc updates and the quality and streak terms are
    computed once every ``K`` acquisitions and at the episode's end, not after each. Between
    updates the observation holds the last update's scores (the new poses are marked attempted
    and acquired, their scores unknown), the quality and streak terms are absent, and an update
    earns the gains since the last one, so the terms sum as with ``K = 1``. An update runs the
    config's ``recon.loop_iterations`` once over the whole pool, however many images are new.
    ``reward="absorption"`` needs ``K = 1`` (a pose's score is known only after its update).

    ## Episode end
    Terminated when the image pool reaches ``budget`` (scout included; the paper acquired
    about 760), no valid pixel remains or the stop action is played. Truncated after the
    config's ``env.max_episode_steps`` steps (invalid ones included) or after
    ``max_invalid_in_row`` invalid actions in a row.

    ## Arguments
    | argument | default | meaning |
    | --- | --- | --- |
    | ``config`` | ``"fast"`` | built-in name, YAML path or ``Config`` |
    | ``sample`` | ``"random"`` | ``"paper-1"``, ``"paper-2"``, a procedural sample or set (``"random:train"``, ``"random:val"``, ``"random:test"``: a member drawn each episode; ``"random"`` is ``"random:train"``; see ``ctgym.samples.catalog``), a path, or a ``Sample``; ``reset(options={"sample": ...})`` overrides per episode |
    | ``render_mode`` | ``None`` | ``"rgb_array"``: score map with acquired poses beside a slice of the reconstruction and, where MuJoCo has OpenGL (``MUJOCO_GL=egl`` or ``osmesa``), the robot at its current configuration |
    | ``overrides`` | ``None`` | dotted config overrides, e.g. ``{"physics.noise": False}`` |
    | ``measurement_store`` | ``None`` | a measurement data set folder (``ctgym dataset build``, ``ctgym.dataset``): stored images are served, others simulated and stored; episodes are unchanged. A file, a folder of another data-set format or one nothing can be written in is refused here (``ConfigError``) |
    | ``budget``, ``reward``, ``reward_reference``, ``motion_cost_per_s``, ``image_cost``, ``stop_action``, ``streak_weight``, ``invalid_action``, ``invalid_penalty``, ``max_invalid_in_row``, ``coarse_recon_obs``, ``distance_obs``, ``update_every``, ``scout_nside``, ``loop_nside``, ``r_deg``, ``s``, ``device`` | config | shorthands for those config keys |

    ## Info
    ``outcome`` (name) and ``pixel`` (after a pose), ``n_acquired``, ``measurement_time_s``,
    ``invalid_action``, ``stopped`` (the stop action ended the episode), ``reward_terms``,
    ``quality`` and ``quality_ref`` (the loop figures: at reset those of the scout scan, then after
    each update and at the stop), ``action_mask`` (as ``action_masks()``). A policy sees the loop
    figures only here (``ctgym.baselines.Policy.observe``), never in the observation.

    Pickling keeps the configuration and measurement caches; an unpickled environment must be
    ``reset`` before ``step``.

    ## Version history
    * v0: initial release.
    """

    metadata: ClassVar[dict] = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(
        self,
        config: str | Config = "fast",
        sample: str | Sample = "random",
        render_mode: str | None = None,
        overrides: dict[str, Any] | None = None,
        measurement_store: str | None = None,
        **keywords: Any,
    ):
        unknown = sorted(set(keywords) - set(_KEYWORD_OVERRIDES))
        if unknown:
            raise TypeError(
                f"RoboticCTEnv got unknown keyword(s) {unknown}; allowed: config, sample, render_mode, overrides, "
                "measurement_store, " + ", ".join(_KEYWORD_OVERRIDES)
            )
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or one of {self.metadata['render_modes']}, got {render_mode!r}")
        merged = dict(overrides or {})
        merged.update({_KEYWORD_OVERRIDES[k]: v for k, v in keywords.items()})
        self.config: Config = load_config(config, merged)
        torch_device(self.config)  # an unavailable device fails here, before anything is allocated
        self.render_mode = render_mode
        self._sample_spec = sample
        self._fixed_sample = None if is_sample_set(sample) else _resolve_sample(sample)
        self.observation_space, self.action_space = env_spaces(self.config)
        self._robot: RobotCell | None = None
        self._caches: dict[tuple, dict] = {}  # (sample key, noise seed) -> measurement cache, newest last
        self._store = None
        if measurement_store is not None:  # refused here, before any episode, if it cannot be a data set
            self._store = MeasurementStore(measurement_store, self.config)
        self.session: AcquisitionSession | None = None
        self._quality = 0.0
        self._streak = 0.0
        self._invalid_in_row = 0
        self._steps = 0

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, Integral) or seed < 0):
            raise ConfigError(f"reset seed must be None or a non-negative integer, got {seed!r}")
        if options is not None and not isinstance(options, Mapping):
            raise ConfigError(
                f"reset options must be None or a dict (keys: sample, noise_seed), got {type(options).__name__} "
                f"{options!r}"
            )
        super().reset(seed=seed)
        options = dict(options or {})
        spec = options.pop("sample", None)
        noise_seed = options.pop("noise_seed", None)
        if options:
            raise ConfigError(f"unknown reset option(s) {sorted(map(str, options))}; allowed: sample, noise_seed")
        if noise_seed is not None and (
            isinstance(noise_seed, bool) or not isinstance(noise_seed, Integral) or not 0 <= noise_seed < 2**63
        ):
            raise ConfigError(f"reset option noise_seed must be a non-negative integer, got {noise_seed!r}")
        if spec is None:
            spec = self._sample_spec
            sample = self._fixed_sample
        else:
            sample = None if is_sample_set(spec) else _resolve_sample(spec)
        if sample is None:
            sample = draw_sample(spec, self.np_random)
        if self._robot is None:  # with a data set, the arm's pose table and plans are kept in it
            self._robot = RobotCell(self.config, data_folder=self._store.folder if self._store is not None else None)
        if self.session is None or self.session.sample.key != sample.key:
            # view plans are keyed by the real poses, which follow the sample: another sample's
            # plans never hit again, and on a stream of new samples would fill the cache for nothing
            clear_plan_cache()
        self.session = None  # the last episode's arrays are freed before the trim, not after
        release_free_memory()
        if self._store is not None:
            cache = self._store.for_sample(sample.key)
        else:
            cache = self._measurement_cache(sample, noise_seed) if sample is self._fixed_sample else None
        self.session = AcquisitionSession(
            self.config, sample, self.np_random, robot=self._robot, measurement_cache=cache, noise_seed=noise_seed
        )
        self.session.scout()
        if not self._valid_pixels().any():
            raise CtGymError(
                f"no valid pose remains after the scout scan of sample {sample.name!r}: the arm reached none of "
                f"the {self.session.coarse.npix} scout directions"
            )
        self._quality = 0.0
        self._streak = 0.0
        self._invalid_in_row = 0
        self._steps = 0
        obs, info = (
            self._obs(),
            self._info(None, self.session.updates[-1].figures, invalid=False, terms={}),
        )  # the scout's
        _check_finite({"observation": obs, "info": info})
        return obs, info

    def step(self, action):
        if self.session is None:
            raise RuntimeError("call reset() before step()")
        pixel = _as_pixel(action, self.action_space.n)
        cfg = self.config.env
        self._steps += 1
        if cfg.stop_action and pixel == self.session.dense.npix:
            return self._stop()
        out_of_steps = self._steps >= cfg.max_episode_steps
        mask = self._valid_pixels()
        if not mask[pixel]:
            if cfg.invalid_action == "raise":
                reason = "already attempted" if self.session.dense.attempted[pixel] else "known unreachable"
                raise ValueError(f"action {pixel} is masked ({reason}); valid actions are where action_masks() is True")
            self._invalid_in_row += 1
            terms = {"invalid": -cfg.invalid_penalty}
            truncated = self._invalid_in_row >= cfg.max_invalid_in_row or out_of_steps
            if truncated and self.session.n_pending:  # the episode's end updates what is pending
                terms.update(self._figure_terms(self.session.update()))
            if truncated and cfg.reward == "final":
                terms["final"] = self.final_quality()
            reward = float(sum(terms.values()))
            return self._checked(self._obs(), reward, False, truncated, self._info(None, invalid=True, terms=terms))
        self._invalid_in_row = 0
        result = self.session.step(pixel, update=cfg.update_every == 1)
        terms: dict[str, float] = {"motion": -cfg.motion_cost_per_s * result.record.move_s}
        if cfg.image_cost > 0:
            terms["exposure"] = -cfg.image_cost if result.record.exposure_s > 0 else 0.0
        if cfg.reward == "absorption" and result.record.score is not None:
            rows, cols = self.session.pool.items[-1].loop_image.shape
            terms["absorption"] = -result.record.score / (rows * cols)
        terminated = self.session.n_acquired >= self.config.acquisition.budget or not self._valid_pixels().any()
        truncated = out_of_steps and not terminated
        figures = result.figures()
        if self.session.n_pending >= cfg.update_every or (self.session.n_pending and (terminated or truncated)):
            figures = self.session.update()
        terms.update(self._figure_terms(figures))
        if cfg.reward == "final" and (terminated or truncated):
            terms["final"] = self.final_quality()
        reward = float(sum(terms.values()))
        info = self._info(result, figures, invalid=False, terms=terms)
        return self._checked(self._obs(), reward, terminated, truncated, info)

    def _stop(self):
        """``step``'s return for the stop action: the episode ends on what was acquired, as at the
        budget (pending images updated; otherwise the figures of the last update, whose gains the
        terms have paid already, or the scout's when no loop image came)."""
        self._invalid_in_row = 0
        figures = self.session.update() if self.session.n_pending else self.session.updates[-1].figures
        terms = self._figure_terms(figures)
        if self.config.env.reward == "final":
            terms["final"] = self.final_quality()
        reward = float(sum(terms.values()))
        info = self._info(None, figures, invalid=False, terms=terms, stopped=True)
        return self._checked(self._obs(), reward, True, False, info)

    def _figure_terms(self, figures: dict) -> dict[str, float]:
        """The quality and streak terms of an update's loop ``figures`` (``{}`` between updates):
        each the gain since the last update, so that they sum to the last update's figure."""
        cfg = self.config.env
        ideal = cfg.reward_reference == "ideal"
        quality = figures.get("quality_ref" if ideal else "quality")
        streak = figures.get("streak_ref" if ideal else "streak")
        terms = {}
        if cfg.reward == "quality" and quality is not None:
            terms["quality"] = quality - self._quality
            self._quality = quality
        if cfg.streak_weight > 0 and streak is not None:
            scale = self.session.reference_rms if ideal else self.session.truth_rms
            terms["streak"] = -cfg.streak_weight * (streak - self._streak) / scale
            self._streak = streak
        return terms

    def action_masks(self) -> np.ndarray:
        """``(n,)`` bool over ``action_space``, True where the action is valid (sb3-contrib's
        MaskablePPO reads this): the pixels' validity, then with the stop action a True."""
        if self.session is None or self.session.dense is None:
            return np.ones(self.action_space.n, dtype=bool)
        if self.config.env.stop_action:
            return np.append(self._valid_pixels(), True)
        return self._valid_pixels()

    def _valid_pixels(self) -> np.ndarray:
        """``(npix,)`` bool, True where a pixel is a valid action (not attempted, not unreachable)."""
        return self.session.dense.valid

    def render(self):
        if self.render_mode != "rgb_array" or self.session is None:
            return None
        from ctgym.plots import episode_frame

        try:  # a failed GL set-up is remembered by the scene, so this costs nothing the second time
            robot_view = self._robot.render(self.session.q, width=320, height=240)
        except RobotError:  # no OpenGL backend (set MUJOCO_GL=egl or osmesa): the frame goes without
            robot_view = None
        return episode_frame(self.session, robot_view)

    # ------------------------------------------------------------------ helpers
    def final_quality(self) -> float:
        """The headline quality of the full reconstruction of the pool on the final grid:
        ``quality_ref`` (``reward_reference="ideal"``) or ``quality`` against the truth."""
        metrics = self.session.evaluate_final(with_ssim=False).metrics
        name = "quality_ref" if self.config.env.reward_reference == "ideal" else "quality"
        if metrics[name] is None:
            raise CtGymError(f"final {name} of sample {self.session.sample.name!r}: {metrics['missing'][name]}")
        return float(metrics[name])

    def _measurement_cache(self, sample: Sample, noise_seed: int | None) -> dict:
        """The fixed sample's image cache for this noise seed; the caches of other noise seeds
        beyond the newest ``_MEASUREMENT_CACHES`` are dropped, so memory stays bounded."""
        key = (sample.key, self.config.physics.noise_seed if noise_seed is None else int(noise_seed))
        cache = self._caches.pop(key, {})
        self._caches[key] = cache
        while len(self._caches) > _MEASUREMENT_CACHES:
            self._caches.pop(next(iter(self._caches)))
        return cache

    @staticmethod
    def _checked(obs, reward, terminated, truncated, info):
        """``step``'s return value, after checking every float in it is finite."""
        _check_finite({"observation": obs, "reward": reward, "info": info})
        return obs, reward, terminated, truncated, info

    def _obs(self) -> dict[str, np.ndarray]:
        env_cfg = self.config.env
        return build_observation(
            self.session, self.config.acquisition.budget, env_cfg.coarse_recon_obs, env_cfg.distance_obs
        )

    def _info(self, result, figures: dict | None = None, *, invalid: bool, terms: dict, stopped=False) -> dict:
        s = self.session
        info = {
            "n_acquired": s.n_acquired,
            "measurement_time_s": s.measurement_time_s,
            "invalid_action": invalid,
            "stopped": stopped,
            "reward_terms": dict(terms),
            "action_mask": self.action_masks(),
        }
        if result is not None:
            info["outcome"] = Outcome(result.outcome).name.lower()
            info["pixel"] = result.record.pixel
        for name in ("quality", "quality_ref"):
            if (figures or {}).get(name) is not None:
                info[name] = figures[name]
        return info

    def __getstate__(self):
        # The MuJoCo model and the episode in progress are not pickled: an unpickled env is
        # rebuilt lazily and must be reset before stepping. Measurement caches travel.
        state = self.__dict__.copy()
        state["_robot"] = None
        state["session"] = None
        return state


def _check_finite(value, key: str = "") -> None:
    """Raise ``NonFiniteError`` naming the first NaN or infinite float in nested dicts, lists and arrays."""
    if isinstance(value, Mapping):
        for k, v in value.items():
            _check_finite(v, f"{key}[{k!r}]" if key else str(k))
    elif isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            _check_finite(v, f"{key}[{i}]")
    elif isinstance(value, (float, np.floating, np.ndarray)) or hasattr(value, "detach"):
        arr = np.asarray(value.detach().cpu() if hasattr(value, "detach") else value)
        if arr.dtype.kind in "fc" and not np.all(np.isfinite(arr)):
            bad = np.flatnonzero(~np.isfinite(arr.reshape(-1)))
            raise NonFiniteError(
                f"the environment computed a non-finite value for {key}: {arr.reshape(-1)[bad[0]]} "
                f"({bad.size} of {arr.size} entries); this is a bug or an input ctgym should have refused"
            )


def _resolve_sample(spec) -> Sample:
    return spec if isinstance(spec, Sample) else get_sample(spec)


def _as_pixel(action, n: int) -> int:
    arr = np.asarray(action)
    if arr.size != 1 or not np.issubdtype(arr.dtype, np.integer):
        raise ValueError(f"action must be one integer in [0, {n}), got {action!r}")
    pixel = int(arr.reshape(()))
    if not 0 <= pixel < n:
        raise ValueError(f"action {pixel} is outside the action space Discrete({n})")
    return pixel
