"""A simulated multirotor with PX4-like flight modes (no MAVLink here).

One model serves two purposes: the ``kinematic`` backend steps it on a simulated clock,
and the MAVLink test vehicle (:mod:`ceda.flight.sitl`) wraps it in the PX4 dialect so the
real MAVSDK library can fly it. Both therefore fly the same dynamics.

**Horizontal dynamics (calibrated to PX4 SITL, docs/flight.md).** PX4's multicopter
position controller (``PositionControl``) on a point mass with linear drag:

* position P loop plus velocity feed-forward -> velocity setpoint, limited to
  ``max_speed_xy`` with the position correction kept first (PX4 ``constrainXY``);
* velocity PID -> acceleration setpoint (``MPC_XY_VEL_P/I/D_ACC``; the D term acts on the
  low-pass-filtered measured acceleration), limited by the tilt limit
  (``g·tan(MPC_TILTMAX_AIR)``), with PX4's tracking anti-windup of the integrator;
* offboard position setpoints get no acceleration or jerk limiting (measured);
* the attitude follows the commanded tilt after a dead time ``response_delay_s`` with a
  first-order lag ``tilt_tau_s`` (both fitted to the recorded PX4 step responses);
* the thrust's horizontal part ``g·tan(tilt)`` against linear drag ``drag_per_s · v``
  (PX4 SIH: ``SIH_KDV / SIH_MASS`` = 1 /s), so the speed tops out near 9.8 m/s at 45°.

Vertically a P / P cascade with climb, descent and acceleration limits (not calibrated).
The defaults are PX4 defaults (parameter names in the comments); the fitted values and
how well the model reproduces the recorded PX4 responses are in docs/flight.md
(``python -m ceda.flight.calibration``).

The state is plain Python floats: for one to a few vehicles that is ~10x faster than
NumPy on 3-vectors, and it keeps each step bit-for-bit deterministic.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from enum import IntEnum

G = 9.80665  # CONSTANTS_ONE_G


class FlightMode(IntEnum):
    """The PX4 modes the model implements (PX4 main/sub modes in :mod:`ceda.flight.sitl`)."""

    POSCTL = 0  # no pilot input here: behaves like HOLD
    OFFBOARD = 1
    TAKEOFF = 2
    HOLD = 3  # AUTO.LOITER
    LAND = 4
    RTL = 5


# modes a user can select and arm in (PX4 returns to the last of them after a disarm)
ARMABLE_MODES = (FlightMode.POSCTL, FlightMode.OFFBOARD, FlightMode.HOLD)
# what PX4 1.16/1.17 says when it refuses to arm in offboard without a setpoint stream
# (health failure ``offboard_control_signal_lost``)
ARM_DENIED_HEALTH = "Arming denied: Resolve system health failures first"


class LandedState(IntEnum):
    """MAVLink ``MAV_LANDED_STATE`` values."""

    UNDEFINED = 0
    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


@dataclass(frozen=True)
class MultirotorParams:
    """Controller gains, limits, plant and autopilot timings (PX4 names where one exists).

    The horizontal loop gains are PX4 1.16/1.17 defaults as read from PX4 SITL
    (``px4-sitl/params.json``); ``drag_per_s`` is SIH's ``SIH_KDV / SIH_MASS``;
    ``response_delay_s`` and ``tilt_tau_s`` are fitted to the recorded step responses.
    """

    pos_gain_xy: float = 0.95  # MPC_XY_P
    pos_gain_z: float = 1.0  # MPC_Z_P
    vel_gain_xy: float = 1.8  # MPC_XY_VEL_P_ACC
    vel_int_xy: float = 0.4  # MPC_XY_VEL_I_ACC
    vel_der_xy: float = 0.2  # MPC_XY_VEL_D_ACC
    vel_der_lp_hz: float = 5.0  # MPC_VELD_LP: low-pass of the velocity derivative
    vel_gain_z: float = 4.0  # MPC_Z_VEL_P_ACC
    max_speed_xy: float = 12.0  # MPC_XY_VEL_MAX
    max_speed_up: float = 3.0  # MPC_Z_VEL_MAX_UP
    max_speed_down: float = 1.5  # MPC_Z_VEL_MAX_DN
    tilt_max_deg: float = 45.0  # MPC_TILTMAX_AIR: the horizontal acceleration limit
    max_accel_z: float = 4.0  # MPC_ACC_UP_MAX
    drag_per_s: float = 1.0  # SIH_KDV / SIH_MASS: linear drag, (m/s²) per (m/s)
    response_delay_s: float = 0.08  # fitted: dead time before the attitude responds
    tilt_tau_s: float = 0.25  # fitted: time constant of the tilt response
    takeoff_speed: float = 1.5  # MPC_TKO_SPEED
    land_speed: float = 0.7  # MPC_LAND_SPEED
    takeoff_alt: float = 2.5  # MIS_TAKEOFF_ALT (m above the ground reading)
    ready_after_s: float = 1.0  # armable this long after boot (PX4 SITL: ~6 s)
    disarm_after_land_s: float = 2.0  # COM_DISARM_LAND
    disarm_preflight_s: float = 10.0  # COM_DISARM_PRFLT
    offboard_loss_s: float = 1.0  # COM_OF_LOSS_T: setpoints older than this -> HOLD
    offboard_fresh_s: float = 0.5  # offboard is accepted only with a setpoint this recent
    dt: float = 0.02  # integration step (50 Hz)

    def __post_init__(self) -> None:
        for name, value in self.__dict__.items():
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"MultirotorParams.{name} = {value!r} must be finite and >= 0")
        if self.dt <= 0:
            raise ValueError(f"MultirotorParams.dt = {self.dt!r} must be > 0")
        if not 0 < self.tilt_max_deg < 90:
            raise ValueError(
                f"MultirotorParams.tilt_max_deg = {self.tilt_max_deg!r} must be in (0, 90)"
            )

    @property
    def max_accel_xy(self) -> float:
        """The horizontal thrust acceleration at the tilt limit (m/s²)."""
        return G * math.tan(math.radians(self.tilt_max_deg))

    @property
    def top_speed_xy(self) -> float:
        """Steady speed at the tilt limit against the drag (m/s)."""
        if self.drag_per_s <= 0:
            return self.max_speed_xy
        return min(self.max_speed_xy, self.max_accel_xy / self.drag_per_s)


def _clip_norm(x: float, y: float, limit: float) -> tuple[float, float]:
    n = math.hypot(x, y)
    if n > limit > 0:
        s = limit / n
        return x * s, y * s
    return x, y


def _clip(v: float, lo: float, hi: float) -> float:
    return lo if v < lo else hi if v > hi else v


def constrain_xy(vx: float, vy: float, fx: float, fy: float, limit: float) -> tuple[float, float]:
    """PX4 ``ControlMath::constrainXY``: ``v + f`` limited to ``limit``, keeping as much of
    ``v`` (the position correction) as fits and filling up with the feed-forward ``f``."""
    sx, sy = vx + fx, vy + fy
    if math.hypot(sx, sy) <= limit:
        return sx, sy
    nv = math.hypot(vx, vy)
    if nv >= limit:
        return vx / nv * limit, vy / nv * limit
    nf = math.hypot(fx, fy)
    if nf < 1e-9:
        return sx, sy
    # v + s·f on the circle of radius limit, s in [0, 1]
    ux, uy = fx / nf, fy / nf
    b = vx * ux + vy * uy
    s = -b + math.sqrt(max(b * b - (nv * nv - limit * limit), 0.0))
    return vx + s * ux, vy + s * uy


class SimMultirotor:
    """One vehicle: physics, a PX4-like mode machine, arming rules and auto-disarm.

    Positions are in the vehicle's local NED frame; on the ground ``down`` reads
    ``ground_down`` (PX4 SITL: 0.2–0.8 m), and heights are measured from it.
    """

    def __init__(
        self,
        params: MultirotorParams | None = None,
        north: float = 0.0,
        east: float = 0.0,
        ground_down: float = 0.0,
    ) -> None:
        self.p = params or MultirotorParams()
        self.t = 0.0
        self.ground_down = float(ground_down)
        self.n, self.e, self.d = float(north), float(east), self.ground_down
        self.vn = self.ve = self.vd = 0.0
        self.an = self.ae = 0.0  # horizontal acceleration setpoint after the tilt limit
        self.tilt_n = self.tilt_e = 0.0  # attitude: tilt (rad) towards north / east
        self.yaw = 0.0
        self._reset_loops()
        self.armed = False
        self.on_ground = True
        self.mode = FlightMode.POSCTL
        self.user_mode = FlightMode.POSCTL  # last user-selected mode that allows arming
        self._hold = (self.n, self.e, self.d)
        self._takeoff_target = self.ground_down
        self._sp_pos: tuple[float, float, float] | None = None  # offboard position (None: hold)
        self._sp_vel = (0.0, 0.0, 0.0)
        self._sp_acc = (0.0, 0.0)
        self._sp_yaw = 0.0
        self._sp_time = -math.inf
        self._ground_since = 0.0  # when it last touched down (auto-disarm timer)
        self._flew = False  # has left the ground since arming
        self.events: list[str] = []  # autopilot messages (failsafes, auto-disarm)

    def _reset_loops(self) -> None:
        self._in = self._ie = 0.0  # velocity-loop integrators
        self._dvn = self._dve = 0.0  # low-pass-filtered velocity derivative (D term)
        self._pvn = self._pve = 0.0  # velocity at the previous step
        # commanded tilt waiting out the response delay: (time, tilt north, tilt east)
        self._pending: deque[tuple[float, float, float]] = deque()
        self._tilt_cmd = (0.0, 0.0)

    # ----------------------------------------------------------------- state

    @property
    def height(self) -> float:
        return self.ground_down - self.d

    @property
    def landed_state(self) -> LandedState:
        if self.on_ground:
            return LandedState.ON_GROUND
        if self.mode == FlightMode.TAKEOFF:
            return LandedState.TAKEOFF
        if self.mode == FlightMode.LAND:
            return LandedState.LANDING
        return LandedState.IN_AIR

    @property
    def ready(self) -> bool:
        """Pre-arm checks pass (PX4: estimator converged some seconds after boot)."""
        return self.t >= self.p.ready_after_s

    @property
    def tilt(self) -> float:
        """Tilt of the thrust axis from the vertical (rad)."""
        return math.hypot(self.tilt_n, self.tilt_e)

    def offboard_setpoint_age(self) -> float:
        return self.t - self._sp_time

    def place(
        self, north: float, east: float, height: float, vn: float = 0.0, ve: float = 0.0
    ) -> None:
        """Put the vehicle in the air, armed, in offboard, at this state (calibration replays
        start from a recorded state); the tilt is the one that holds ``(vn, ve)`` against
        the drag."""
        self.n, self.e, self.d = float(north), float(east), self.ground_down - float(height)
        self.vn, self.ve, self.vd = float(vn), float(ve), 0.0
        self.armed, self.on_ground, self._flew = True, False, True
        self._reset_loops()
        k = self.p.drag_per_s
        self._in, self._ie = k * self.vn, k * self.ve  # the integrator carries the drag
        a = k * math.hypot(self.vn, self.ve)
        s = math.atan(a / G) / a if a > 1e-12 else 1.0 / G
        self.tilt_n, self.tilt_e = k * self.vn * s, k * self.ve * s
        self._tilt_cmd = (self.tilt_n, self.tilt_e)
        self.set_offboard_setpoint((self.n, self.e, self.d))
        self.mode = self.user_mode = FlightMode.OFFBOARD

    # ----------------------------------------------------------------- commands

    def arm(self) -> tuple[bool, str]:
        if self.armed:
            return True, "already armed"
        if not self.ready:
            return False, "Arming denied: pre-arm checks not passed yet"
        if not self.on_ground:
            return False, "Arming denied: not landed"
        if (
            self.mode == FlightMode.OFFBOARD
            and self.offboard_setpoint_age() > self.p.offboard_loss_s
        ):
            # PX4: offboard_control_signal_lost is a health failure in offboard mode
            return False, ARM_DENIED_HEALTH
        self.armed = True
        self._flew = False
        self._ground_since = self.t
        self._set_hold()
        return True, "armed"

    def disarm(self, force: bool = False) -> tuple[bool, str]:
        if not self.armed:
            return True, "already disarmed"
        if not self.on_ground and not force:
            return False, "Disarming denied: not landed"
        self.armed = False
        self.vn = self.ve = self.vd = 0.0
        if self.mode not in ARMABLE_MODES:
            # PX4 goes back to the last user-selected mode that allows arming
            self.mode = self.user_mode
        return True, "disarmed"

    def takeoff(self, height: float | None = None) -> tuple[bool, str]:
        if not self.armed:
            return False, "not armed"
        h = self.p.takeoff_alt if height is None or not math.isfinite(height) else height
        self._takeoff_target = self.ground_down - max(h, 0.5)
        self._hold = (self.n, self.e, self._takeoff_target)
        self.mode = FlightMode.TAKEOFF
        return True, "taking off"

    def land(self) -> tuple[bool, str]:
        if not self.armed:
            return False, "not armed"
        self._hold = (self.n, self.e, self.d)
        self.mode = FlightMode.LAND
        return True, "landing"

    def hold(self, user: bool = True) -> tuple[bool, str]:
        """Hold (AUTO.LOITER); ``user=False`` for the autopilot's own failsafe switch."""
        self._set_hold()
        self.mode = FlightMode.HOLD
        if user:
            self.user_mode = FlightMode.HOLD
        return True, "holding"

    def return_to_launch(self) -> tuple[bool, str]:
        if not self.armed:
            return False, "not armed"
        self.mode = FlightMode.RTL
        return True, "returning"

    def set_offboard_setpoint(
        self,
        pos: tuple[float, float, float] | None,
        vel: tuple[float, float, float] = (0.0, 0.0, 0.0),
        yaw: float | None = None,
        acc: tuple[float, float] = (0.0, 0.0),
    ) -> None:
        """A position setpoint (``None``: velocity only) with velocity and horizontal
        acceleration feed-forward."""
        self._sp_pos = pos
        self._sp_vel = vel
        self._sp_acc = acc
        if yaw is not None and math.isfinite(yaw):
            self._sp_yaw = yaw
        self._sp_time = self.t

    def refresh_offboard_setpoint(self) -> None:
        """The same setpoint arrived again (a streaming client re-sends it)."""
        self._sp_time = self.t

    def start_offboard(self) -> tuple[bool, str]:
        # PX4 refuses offboard unless setpoints are already streaming
        if self.offboard_setpoint_age() > self.p.offboard_fresh_s:
            return False, "no recent offboard setpoint"
        self.mode = self.user_mode = FlightMode.OFFBOARD
        return True, "offboard"

    def set_posctl(self) -> tuple[bool, str]:
        self._set_hold()
        self.mode = self.user_mode = FlightMode.POSCTL
        return True, "position"

    def _set_hold(self) -> None:
        self._hold = (self.n, self.e, self.d if not self.on_ground else self.ground_down)

    # ----------------------------------------------------------------- dynamics

    def advance(self, duration: float, disturbance: tuple[float, float] = (0.0, 0.0)) -> None:
        """Integrate ``duration`` seconds in steps of at most ``params.dt``."""
        left = duration
        while left > 1e-12:
            h = self.p.dt if left > self.p.dt else left
            self.step(h, disturbance)
            left -= h

    def _setpoint(self) -> tuple[float, float, float, float, float, float, float, float]:
        """This mode's position setpoint, velocity and acceleration feed-forward."""
        mode = self.mode
        if mode == FlightMode.OFFBOARD:
            ff_n, ff_e, ff_d = self._sp_vel
            if self._sp_pos is None:
                sp_n, sp_e, sp_d = self.n, self.e, self.d
            else:
                sp_n, sp_e, sp_d = self._sp_pos
            return sp_n, sp_e, sp_d, ff_n, ff_e, ff_d, self._sp_acc[0], self._sp_acc[1]
        if mode == FlightMode.RTL:
            # fly home at the current height, then land (PX4 RTL without a climb)
            return 0.0, 0.0, self._hold[2], 0.0, 0.0, 0.0, 0.0, 0.0
        sp_n, sp_e, sp_d = self._hold  # HOLD, POSCTL, LAND, TAKEOFF
        return sp_n, sp_e, sp_d, 0.0, 0.0, 0.0, 0.0, 0.0

    def step(self, dt: float, disturbance: tuple[float, float] = (0.0, 0.0)) -> None:
        p = self.p
        self.t += dt
        if not self.armed:
            self._rest()
            return
        self._mode_logic()
        if not self.armed:  # it has just auto-disarmed
            self._rest()
            return
        sp_n, sp_e, sp_d, ff_n, ff_e, ff_d, af_n, af_e = self._setpoint()
        vd_limit_up = p.takeoff_speed if self.mode == FlightMode.TAKEOFF else p.max_speed_up
        if self.mode == FlightMode.LAND:
            vd_sp = p.land_speed
        else:
            vd_sp = ff_d + p.pos_gain_z * (sp_d - self.d)
            vd_sp = _clip(vd_sp, -vd_limit_up, p.max_speed_down)
        if self.on_ground:
            if vd_sp >= -0.05:  # not asked to climb: stay on the ground
                self._rest()
                return
            self.on_ground = False
            self._flew = True
        vn_sp, ve_sp = constrain_xy(
            p.pos_gain_xy * (sp_n - self.n),
            p.pos_gain_xy * (sp_e - self.e),
            ff_n,
            ff_e,
            p.max_speed_xy,
        )
        self._velocity_loop(vn_sp, ve_sp, af_n, af_e, dt)
        an, ae = self._attitude(dt)
        ad = _clip(p.vel_gain_z * (vd_sp - self.vd), -p.max_accel_z, p.max_accel_z)
        k = p.drag_per_s
        an += disturbance[0] - k * self.vn
        ae += disturbance[1] - k * self.ve
        # semi-implicit Euler
        self._pvn, self._pve = self.vn, self.ve
        self.vn += an * dt
        self.ve += ae * dt
        self.vd += ad * dt
        self.n += self.vn * dt
        self.e += self.ve * dt
        self.d += self.vd * dt
        # the D term's input: the measured acceleration through PX4's first-order low-pass
        alpha = 1.0 - math.exp(-2.0 * math.pi * p.vel_der_lp_hz * dt)
        self._dvn += alpha * ((self.vn - self._pvn) / dt - self._dvn)
        self._dve += alpha * ((self.ve - self._pve) / dt - self._dve)
        self.yaw = self._sp_yaw if self.mode == FlightMode.OFFBOARD else self.yaw
        if self.d >= self.ground_down and self.vd >= 0:
            # touchdown
            self.d = self.ground_down
            self._rest()
            self.on_ground = True
            self._ground_since = self.t

    def _rest(self) -> None:
        self.vn = self.ve = self.vd = 0.0
        self.an = self.ae = 0.0
        self.tilt_n = self.tilt_e = 0.0
        self._reset_loops()

    def _velocity_loop(
        self, vn_sp: float, ve_sp: float, af_n: float, af_e: float, dt: float
    ) -> None:
        """PX4 velocity PID with tracking anti-windup -> the tilt it commands."""
        p = self.p
        en, ee = vn_sp - self.vn, ve_sp - self.ve
        an = af_n + p.vel_gain_xy * en + self._in - p.vel_der_xy * self._dvn
        ae = af_e + p.vel_gain_xy * ee + self._ie - p.vel_der_xy * self._dve
        pn, pe = _clip_norm(an, ae, p.max_accel_xy)
        if p.vel_gain_xy > 0 and (pn != an or pe != ae):
            # PX4: during saturation the integrator is used to unsaturate the output
            arw = 2.0 / p.vel_gain_xy
            en -= arw * (an - pn)
            ee -= arw * (ae - pe)
        self._in += p.vel_int_xy * en * dt
        self._ie += p.vel_int_xy * ee * dt
        self.an, self.ae = pn, pe
        # the commanded thrust direction as a tilt vector (angle from the vertical)
        norm = math.hypot(pn, pe)
        s = math.atan(norm / G) / norm if norm > 1e-12 else 1.0 / G
        self._pending.append((self.t, pn * s, pe * s))

    def _attitude(self, dt: float) -> tuple[float, float]:
        """The tilt after the response delay and lag -> horizontal thrust acceleration."""
        p = self.p
        due = self.t - p.response_delay_s + 1e-9
        while self._pending and self._pending[0][0] <= due:
            _, tn, te = self._pending.popleft()
            self._tilt_cmd = (tn, te)
        a = 1.0 - math.exp(-dt / p.tilt_tau_s) if p.tilt_tau_s > 0 else 1.0
        self.tilt_n += a * (self._tilt_cmd[0] - self.tilt_n)
        self.tilt_e += a * (self._tilt_cmd[1] - self.tilt_e)
        tilt = math.hypot(self.tilt_n, self.tilt_e)
        s = G * math.tan(tilt) / tilt if tilt > 1e-12 else G
        return self.tilt_n * s, self.tilt_e * s

    def _mode_logic(self) -> None:
        p = self.p
        if self.mode == FlightMode.OFFBOARD and self.offboard_setpoint_age() > p.offboard_loss_s:
            self.events.append("offboard setpoints lost: holding")
            self.hold(user=False)
        elif self.mode == FlightMode.TAKEOFF and self.d <= self._takeoff_target + 0.1:
            self.mode = FlightMode.HOLD
            self._hold = (self._hold[0], self._hold[1], self._takeoff_target)
        elif self.mode == FlightMode.RTL and math.hypot(self.n, self.e) < 0.5:
            self.land()
        if self.on_ground:
            idle = self.t - self._ground_since
            if self._flew and idle >= p.disarm_after_land_s:
                self.events.append("landed: auto-disarmed")
                self.disarm()
            elif not self._flew and idle >= p.disarm_preflight_s:
                self.events.append("no takeoff after arming: auto-disarmed")
                self.disarm()
