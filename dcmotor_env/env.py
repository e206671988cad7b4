"""The Gymnasium env ``DCMotorPID-v0``: PID gains chosen every 0.01 s, motor simulated every 1e-4 s."""

from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from dcmotor_env import metrics as mt
from dcmotor_env import validate as v
from dcmotor_env.actions import ActionMap
from dcmotor_env.batch import MotorBatch
from dcmotor_env.params import RPM_PER_RAD_S, GainBounds, PlantConfig, get_preset
from dcmotor_env.scenario import Scenario, as_scenario

#: Observation layout and the scale s of each entry: obs = clip(asinh(x / s), -OBS_LIMIT, OBS_LIMIT).
OBS_NAMES = ("error", "integral", "derivative", "speed", "setpoint")
OBS_SCALES = np.array([10.0, 0.1, 1000.0, 100.0, 100.0])
OBS_LIMIT = 25.0


@dataclass(frozen=True)
class EnvConfig:
    """Everything that defines the task (shared by the single and the vector env)."""

    plant: PlantConfig
    action_map: ActionMap
    weights: tuple[float, float, float, float]
    scenario: Scenario | None
    reward_j_scale: float = 1.0

    @classmethod
    def build(
        cls,
        preset: str | PlantConfig,
        gain_bounds: GainBounds | Sequence[Sequence[float]] | None,
        action_map: str,
        action_decades: Sequence[float],
        weights: Sequence[float],
        scenario: Scenario | Mapping[str, Any] | str | None,
        reward_j_scale: float = 1.0,
    ) -> EnvConfig:
        j_scale = v.positive("DCMotorPID-v0", "reward_j_scale", reward_j_scale)
        if gain_bounds is None:
            gb = get_preset(preset).box  # the plant's
        elif isinstance(gain_bounds, GainBounds):
            gb = gain_bounds
        else:
            try:
                if isinstance(gain_bounds, (str, bytes)):
                    raise TypeError
                lo, hi = gain_bounds
            except (TypeError, ValueError):
                raise ValueError(
                    f"DCMotorPID-v0.gain_bounds = {gain_bounds!r}: must be a GainBounds or (low, high), each"
                    " 3 numbers (Kp, Ki, Kd)"
                ) from None
            gb = GainBounds(lo, hi)  # type: ignore[arg-type]  # GainBounds checks they are 3 numbers
        return cls(
            plant=get_preset(preset),
            action_map=ActionMap(gb, action_map, action_decades),  # type: ignore[arg-type]
            weights=mt.check_weights(weights),
            scenario=None if scenario is None else as_scenario(scenario),
            reward_j_scale=j_scale,
        )

    def observation_space(self) -> spaces.Box:
        return spaces.Box(-OBS_LIMIT, OBS_LIMIT, shape=(len(OBS_NAMES),), dtype=np.float32)

    def action_space(self) -> spaces.Box:
        return spaces.Box(-1.0, 1.0, shape=(3,), dtype=np.float32)

    def pick_scenario(self, options: Mapping[str, Any] | None, rng: np.random.Generator) -> Scenario:
        if options is None or len(options) == 0:
            return self.scenario if self.scenario is not None else Scenario.sample(rng)
        return Scenario.from_dict(options, rng=rng)


def noise_keys(mb: MotorBatch, rngs: Sequence[np.random.Generator]) -> np.ndarray | None:
    """Per-episode sensor-noise keys, drawn from each env's generator only when the plant is noisy (so a
    noise-free env consumes exactly the draws it always did)."""
    if not mb.noisy:
        return None
    return np.array([r.integers(0, 2**63, dtype=np.uint64) for r in rngs], dtype=np.uint64)


def observe(mb: MotorBatch) -> np.ndarray:
    """(n, 5) float32 observations of a batch (layout ``OBS_NAMES``)."""
    raw = np.empty((mb.n, len(OBS_NAMES)))
    raw[:, :3] = mb.features()
    raw[:, 3] = mb.measured_omega_rad_s  # what the drive measures, not the true speed
    raw[:, 4] = mb.setpoint_rad_s
    raw /= OBS_SCALES
    np.arcsinh(raw, out=raw)
    np.minimum(raw, OBS_LIMIT, out=raw)
    np.maximum(raw, -OBS_LIMIT, out=raw)
    return raw.astype(np.float32)


def potential(mb: MotorBatch, weights: np.ndarray, j_scale: float, final: np.ndarray) -> np.ndarray:
    """``log(1 + J / j_scale)`` of the run's objective so far: partial (pending times = elapsed) unless
    ``final``."""
    j_partial = mb.objective(weights, partial=True)
    if final.any():
        j_partial = np.where(final, mb.objective(weights), j_partial)
    return np.log1p(j_partial / j_scale)


class ActionClipWarning(UserWarning):
    """An action far outside the box [-1, 1]^3 was clipped: most likely gains passed as an action."""


#: how far past the box an action may be before ``ActionClipWarning`` (a Gaussian policy's action a
#: little past the box is normal; gains such as (2.05, 10, 0.009) are not)
CLIP_WARN_MARGIN = 0.5


def check_action(action: Any, n: int | None = None) -> np.ndarray:
    """Validate and clip an action (3,) or, for a vector env, (n, 3); NaN, inf, a complex or text value or
    a bad shape raise ``ValueError``; one far outside the box warns (``ActionClipWarning``)."""
    try:
        raw = np.asarray(action)
        # complex (numpy would drop the imaginary part, also of a complex inside an object array), text
        if raw.dtype.kind not in "biufO" or (raw.dtype.kind == "O" and any(map(np.iscomplexobj, raw.flat))):
            raise TypeError
        a = np.asarray(raw, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"action {action!r:.80}: must be real numbers") from None
    want = (3,) if n is None else (n, 3)
    if a.shape != want:
        raise ValueError(f"action has shape {a.shape}: must be {want}")
    if not np.isfinite(a).all():
        raise ValueError(f"action {a.tolist()}: must be finite (got NaN or inf)")
    rows = a.reshape(-1, 3)
    worst = int(np.abs(rows).max(axis=1).argmax())
    if np.abs(rows[worst]).max() > 1.0 + CLIP_WARN_MARGIN:
        warnings.warn(
            f"action {rows[worst].tolist()} is far outside the action box [-1, 1] and was clipped: actions"
            " are not gains; convert gains with env.unwrapped.gains_to_action(g), or subclass"
            " dcmotor_env.GainController and return gains from decide_gains",
            ActionClipWarning,
            stacklevel=3,
        )
    return np.minimum(np.maximum(a, -1.0), 1.0)


class DCMotorPIDEnv(gym.Env[np.ndarray, np.ndarray]):
    """
    ## Description

    A permanent-magnet DC motor (the paper's 0.5 HP, 6000 rpm model: Ra = 0.027 ohm, La = 2 mH,
    Ke = Kt = 0.0382, J = 5e-5 kg m^2, b = 5e-3 N m s/rad) runs under a discrete PID speed controller,
    ``V = Kp e + Ki int(e) + Kd de/dt`` with e = set-point - speed in rad/s, evaluated every 1e-4 s. The
    agent is the gain scheduler: every 0.01 s it picks (Kp, Ki, Kd) for the next 100 controller steps.
    The motor is integrated exactly (zero-order hold) by the package's one batched kernel.

    ## Action Space

    ``Box(-1, 1, (3,), float32)``, mapped to (Kp, Ki, Kd) within ``gain_bounds`` (default (0, 10) each,
    the paper's GA box). The default ``action_map="log"`` spreads 3, 3 and 4 decades over the range of
    Kp, Ki and Kd (``dcmotor_env.actions``), so that the stable region (Kd below about 0.05) is a large
    share of the action box; ``"linear"`` is the plain map; ``"residual"`` with ``action_decades=(1, 1,
    1)`` is a residual of one decade either way around the documented fixed PID (2.05, 10, 0.009), so
    that the action 0 is a stable controller (for reinforcement learning).
    ``env.unwrapped.action_to_gains(a)`` and ``gains_to_action(g)`` convert. Actions outside the box are
    clipped, and one far outside it (gains passed as an action) warns, ``ActionClipWarning``; NaN, inf,
    complex or text values or a wrong shape raise ``ValueError``. A float64 action is mapped in float64:
    ``gains_to_action(g, dtype=np.float64)`` applies the gains ``g`` exactly, not their float32 rounding.

    Random actions (``env.action_space.sample()``) diverge: in 30 of 30 episodes within 1-5 steps on the
    default map, most of whose box is unstable gains. For reinforcement learning use
    ``action_map="residual", action_decades=(1, 1, 1), reward_j_scale=1e-3`` (the settings of ``dcmotor
    train-sb3`` and the shipped PPO), whose action 0 is a stable controller and whose reward counts a 2x
    better J the same on every kind of step, with a policy that starts near 0 (the shipped PPO's
    ``log_std_init = -4``): uniform random actions still diverge there, within 1-36 steps (docs/guide-rl.md).

    ## Observation Space

    ``Box(-25, 25, (5,), float32)``: ``asinh(x / s)`` of

    | index | quantity                 | unit    | scale s |
    |-------|--------------------------|---------|---------|
    | 0     | error e = set-point - w  | rad/s   | 10      |
    | 1     | integral of e (the PID's)| rad     | 0.1     |
    | 2     | de/dt (the PID's)        | rad/s^2 | 1000    |
    | 3     | speed w                  | rad/s   | 100     |
    | 4     | set-point                | rad/s   | 100     |

    Entries 0-2 are the paper's three LSTM features; their raw SI values are in ``info["features"]``.
    Error and speed are what the PID measured (``info["measured_omega_rpm"]``): the true speed, unless the
    plant has an encoder or sensor noise (the ``realistic`` preset).

    ## Rewards

    Dense and potential-based: ``r_t = Phi_{t-1} - Phi_t`` with ``Phi_t = log(1 + J_t / s)``, where
    ``J_t`` is the paper's eq.-21 objective (``dcmotor_env.metrics.objective``, weights ``weights``) of the
    run so far, a rise or settling time still pending counting as the time elapsed, and ``s =
    reward_j_scale`` (default 1); on the last step ``J`` is the final objective. The return is
    ``log(1 + J_0 / s) - log(1 + J / s)``: for a given scenario a lower objective always means a higher
    return. With ``s`` well below the objectives (e.g. 1e-3; upward steps reach J ~ 0.01, downward ones
    J ~ 1) the return is close to ``log(J_0 / J)``, so a 2x improvement counts the same on every kind of
    step, as in the benchmark's J / J_oracle ratios.

    ## Starting State

    The motor runs in steady state at ``omega0_rpm`` under the initial load (i0 = (T_L + b w0) / Kt); the
    PID integral is 0 (with ``bumpless_start``, as in ``realistic``: Ki I starts at the holding voltage)
    and the first derivative sample is 0. The scenario comes from ``reset(options=...)``
    (keys of ``dcmotor_env.Scenario``: ``omega0_rpm``, ``setpoint_rpm``, ``load_torque_nm``,
    ``duration_s``, or ``{"scenario": "trial1" | "trial2" | "trial3", "seed": s}``; missing keys are drawn
    at random), else the ``scenario`` argument, else a random condition from the paper's ranges
    (w0 in [500, 3000] rpm, set-point in [0, 3000] rpm, T_L in [0, 0.5] N m), using ``self.np_random``.
    A scenario whose w0 or a set-point is beyond ``omega_limit_rpm``, or a load beyond 1000 N m
    (``scenario.MAX_LOAD_NM``), is refused with a ``ValueError`` naming the field.

    ## Episode End

    ``truncated`` when the scenario's ``duration_s`` has elapsed (1.5 s = 150 steps by default, 500 for
    Trial 3); ``terminated`` when the motor diverges (non-finite state or |w| above the plant's
    ``omega_limit_rpm``), which costs the finite divergence penalty in the objective.
    ``info`` holds ``time_s``, ``omega_rpm`` (true), ``measured_omega_rpm``, ``setpoint_rpm``,
    ``voltage_v`` (the voltage over the last substep; after reset the steady voltage that held omega0),
    ``current_a``, ``load_torque_nm``, ``gains`` and ``features`` after every step, and ``metrics`` (for a
    multi-step profile: the mean over segments, with ``metrics["segments"]``) and ``objective`` on the
    last one.

    ## Arguments

    ``gym.make("DCMotorPID-v0", preset="paper", gain_bounds=None, action_map="log",
    action_decades=(3, 3, 4), weights=(1, 1, 1, 1), scenario=None, render_mode=None,
    reward_j_scale=1.0)``;
    ``preset`` is ``"paper"`` (no voltage limit), ``"realistic"`` (a drive: +-24 V, 80 A, anti-windup,
    filtered derivative on the measurement, bumpless start, 20-bit encoder) or a ``PlantConfig``.
    Unknown keywords raise ``TypeError``.

    ## Version History

    * v0: initial version; the ``"residual"`` action map and ``reward_j_scale`` were added later (the
      defaults are unchanged). Later still: the drive features of ``PlantConfig`` and
      ``info["measured_omega_rpm"]``; the ``realistic`` preset now uses them (the ``paper`` preset and its
      trajectories are unchanged; ``info["voltage_v"]`` after reset is now the holding voltage, not 0).
      Scenarios beyond the speed limit or 1000 N m are refused (they overflowed the features before).
      Complex actions are refused (numpy dropped their imaginary part), and actions far outside the box
      warn.
    """

    metadata: dict[str, Any] = {"render_modes": ["rgb_array"], "render_fps": 100}  # noqa: RUF012

    def __init__(
        self,
        preset: str | PlantConfig = "paper",
        gain_bounds: GainBounds | Sequence[Sequence[float]] | None = None,
        action_map: str = "log",
        action_decades: Sequence[float] = (3.0, 3.0, 4.0),
        weights: Sequence[float] = (1.0, 1.0, 1.0, 1.0),
        scenario: Scenario | Mapping[str, Any] | str | None = None,
        render_mode: str | None = None,
        reward_j_scale: float = 1.0,
    ) -> None:
        self.config = EnvConfig.build(
            preset, gain_bounds, action_map, action_decades, weights, scenario, reward_j_scale
        )
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode = {render_mode!r}: must be None or one of {self.metadata['render_modes']}"
            )
        self.render_mode = render_mode
        self.observation_space = self.config.observation_space()
        self.action_space = self.config.action_space()
        self._mb = MotorBatch(self.config.plant, 1)
        self._w = np.asarray(self.config.weights)
        self._per = self.config.plant.substeps_per_control
        self._scenario: Scenario | None = None
        self._phi = 0.0
        self._done = True
        # for render(): samples (t, speed, set-point, voltage) and the gains with the time they were applied
        self._history: list[tuple[float, float, float, float]] = []
        self._gains_history: list[tuple[float, float, float, float]] = []

    # -- action map ----------------------------------------------------------------------------------
    def action_to_gains(self, action: Any) -> np.ndarray:
        """(Kp, Ki, Kd) for an action (clipped to the box)."""
        return self.config.action_map.to_gains(np.asarray(action, dtype=np.float64))

    def gains_to_action(self, gains: Any, dtype: type = np.float32) -> np.ndarray:
        """The action whose gains are ``gains`` (clipped to the gain bounds), in the action space's
        float32, or as ``dtype``: ``dtype=np.float64`` applies exactly the stated gains (float32 rounds
        Kp = 2.05 to 2.0499998, which moves the realistic preset's Trial 1 J by 9 %)."""
        return self.config.action_map.to_action(np.asarray(gains, dtype=np.float64), dtype=dtype)

    @property
    def plant(self) -> PlantConfig:
        return self.config.plant

    @property
    def scenario(self) -> Scenario | None:
        """The current episode's scenario."""
        return self._scenario

    # -- gym API -------------------------------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        rng, rng_seed = self._np_random, self._np_random_seed
        state: Any = None if rng is None else rng.bit_generator.state
        super().reset(seed=seed)
        try:
            sc = self.config.pick_scenario(options, self.np_random)
            self._mb.reset([sc], noise_keys=noise_keys(self._mb, [self.np_random]))
        except BaseException:  # a refused reset loses nothing: not the episode, nor the draws to come
            self._np_random, self._np_random_seed = rng, rng_seed
            if rng is not None:
                rng.bit_generator.state = state
            raise
        self._scenario = sc  # after the batch accepted it: a refused scenario leaves the episode as it was
        self._phi = float(
            potential(self._mb, self._w, self.config.reward_j_scale, np.zeros(1, dtype=bool))[0]
        )
        self._done = False
        self._history = []
        self._gains_history = []
        info = self._info(np.zeros(3))
        if self.render_mode is not None:
            self._remember(None)
        return observe(self._mb)[0], info

    def step(self, action: Any) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        if self._done:
            raise RuntimeError("the episode has ended: call reset() before step()")
        a = check_action(action)
        gains = self.config.action_map.to_gains(a)
        mb = self._mb
        mb.advance(gains[None, :], self._per)
        terminated = bool(mb.diverged[0])
        truncated = bool(mb.step_index[0] >= mb.n_substeps[0]) and not terminated
        end = terminated or truncated
        phi = float(potential(mb, self._w, self.config.reward_j_scale, np.array([end]))[0])
        reward = self._phi - phi
        self._phi = phi
        info = self._info(gains)
        if end:
            self._done = True
            segs = mb.segment_metrics(0)
            info["metrics"] = mt.aggregate(segs)
            info["objective"] = mt.episode_objective(segs, self.config.weights)
        if self.render_mode is not None:
            self._remember(gains)
        return observe(mb)[0], reward, terminated, truncated, info

    def _info(self, gains: np.ndarray) -> dict[str, Any]:
        mb = self._mb
        f = mb.features(slice(0, 1))[0]
        r = mb.row_values(0)
        return {
            "time_s": int(mb.step_index[0]) * mb.plant.dt_s,
            "omega_rpm": r["speed"] * RPM_PER_RAD_S,
            "measured_omega_rpm": r["measured_speed"] * RPM_PER_RAD_S,
            "setpoint_rpm": r["setpoint"] * RPM_PER_RAD_S,
            "voltage_v": r["voltage"],
            "current_a": r["current"],
            "load_torque_nm": r["load"],
            "gains": np.array(gains, dtype=np.float64),
            "features": f,
        }

    def _remember(self, gains: np.ndarray | None) -> None:
        """Record the state after reset (``gains=None``) or after a step that applied ``gains``: those
        gains were in force from the previous sample's time (the step's start) to now."""
        mb = self._mb
        if gains is not None:
            g = [float(x) for x in gains]
            self._gains_history.append((self._history[-1][0], g[0], g[1], g[2]))
        self._history.append(
            (
                float(mb.time_s[0]),
                float(mb.omega_rad_s[0]) * RPM_PER_RAD_S,
                float(mb.setpoint_rad_s[0]) * RPM_PER_RAD_S,
                float(mb.voltage_v[0]),
            )
        )

    def render_series(self) -> dict[str, np.ndarray]:
        """The series ``render()`` draws: samples ``t_s``, ``omega_rpm``, ``setpoint_rpm``, ``voltage_v``
        (n + 1,) from the reset on (the voltage at the reset is NaN: none has been applied yet), and the
        gain steps ``gains_t_s`` (n + 1,) and ``gains`` (n + 1, 3)
        (``render.gain_steps``: row k is in force from ``gains_t_s[k]``, the first from t = 0)."""
        from dcmotor_env.render import gain_steps

        h = np.asarray(self._history, dtype=float).reshape(-1, 4)
        g = np.asarray(self._gains_history, dtype=float).reshape(-1, 4)
        tg, gains = gain_steps(g[:, 0], g[:, 1:], float(h[-1, 0]) if len(h) else 0.0)
        return {
            "t_s": h[:, 0],
            "omega_rpm": h[:, 1],
            "setpoint_rpm": h[:, 2],
            "voltage_v": np.concatenate([[np.nan], h[1:, 3]]) if len(h) else h[:, 3],
            "gains_t_s": tg,
            "gains": gains,
        }

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode='rgb_array' to gym.make")
            return None
        from dcmotor_env.render import render_history

        s = self.render_series()
        return render_history(
            s["t_s"],
            s["omega_rpm"],
            s["setpoint_rpm"],
            s["voltage_v"],
            s["gains"],
            s["gains_t_s"],
            voltage_limit_v=self.config.plant.voltage_limit_v,
        )


__all__ = ["OBS_NAMES", "DCMotorPIDEnv", "EnvConfig"]
