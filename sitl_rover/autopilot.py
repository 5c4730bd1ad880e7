"""ArduPilot Rover logic the SITL emulates: modes, arming, RC overrides, failsafes, RC->servo.

Pure state machine: no sockets, no clocks. Every method takes the boot-clock time `now_s`
(simulated seconds) explicitly; STATUSTEXTs are queued in `texts` for the shell to send. The
behaviour and texts follow `design/ardupilot_rover.md` sections 2-3 (ArduPilot master):

- RC_CHANNELS_OVERRIDE only from sysid SYSID_MYGCS; ch1-8: 65535 ignore, 0 release; ch9-16:
  0/65535 ignore, 65534 release; ch17-18 ignored; per-channel RC_OVERRIDE_TIME (0 disables,
  negative never times out). Overrides count as RC frames.
- Radio failsafe: ch3 < FS_THR_VALUE or no new RC frame for > 0.5 s sets the failsafe bit
  (the no-frame part whatever FS_THR_ENABLE says: no parameter switches the link-loss stop off)
  (MANUAL pilot input forced to 0 at once); after FS_TIMEOUT more, unless in HOLD (FS_OPTIONS
  bit 0) or RTL: STATUSTEXT "Radio Failsafe", overrides cleared, FS_ACTION. "Radio Failsafe
  Cleared" when frames return. GCS failsafe likewise with FS_GCS_ENABLE / FS_GCS_TIMEOUT.
- MANUAL: pwm_to_angle_dz_trim (RCn_MIN/TRIM/MAX/DZ/REVERSED, integer maths, input clamped to
  MIN..MAX after ArduPilot's int16 cast) -> steering +-4500, throttle +-100 -> pwm_from_angle on
  the SERVOn with FUNCTION 26 (steering) / 70 (throttle).

Deliberate differences (documented, because this vehicle has no RC receiver):
- A channel without an active override reads the neutral value of ArduPilot SITL's simulated
  receiver (RCn_TRIM; ch5 1800, ch6 1000, ch7 1000, ch8 1800) instead of freezing its last
  value, so a release or an expired override returns the stick to neutral.
- The radio failsafe's "no new frame" condition is armed by the first RC frame received (a
  receiver-less ArduPilot would enter failsafe 2 s after boot).
- Disarmed, both servo outputs sit at trim (ArduPilot keeps steering live when disarmed).
- The steering servo follows the stick when reversing (ArduPilot's two reversals for
  PILOT_STEER_TYPE 0, in Mode::get_pilot_input and AP_MotorsUGV::output_regular, cancel).
- Modes: MANUAL and HOLD are simulated. ACRO, STEERING and SIMPLE are accepted and drive like
  MANUAL (pilot steering and throttle straight to the servos; the firmware's turn-rate and
  speed controllers are not emulated). LOITER, CIRCLE, RTL, SMART_RTL and GUIDED are accepted
  (this vehicle always knows its position, as a firmware with a healthy EKF does) and stop the
  vehicle as HOLD does (no navigation is emulated). AUTO (no mission), FOLLOW (no target), DOCK
  and INITIALISING are refused ("Flight mode change failed") as the firmware refuses them; an
  unknown number gets "No such mode N".
"""
from __future__ import annotations

from typing import Mapping

MODE_NAMES = {0: "MANUAL", 1: "ACRO", 3: "STEERING", 4: "HOLD", 5: "LOITER", 6: "FOLLOW",
              7: "SIMPLE", 8: "DOCK", 9: "CIRCLE", 10: "AUTO", 11: "RTL", 12: "SMART_RTL",
              15: "GUIDED", 16: "INITIALISING"}
MANUAL, HOLD, RTL, SMART_RTL, INITIALISING = 0, 4, 11, 12, 16
SIMULATED_MODES = frozenset({MANUAL, HOLD, 1, 3, 5, 7, 9, RTL, SMART_RTL, 15})
"""Modes this vehicle enters (see the module docstring for how each one drives)."""
PILOT_MODES = frozenset({MANUAL, 1, 3, 7})
"""Modes whose outputs follow the pilot's steering and throttle (MANUAL, ACRO, STEERING, SIMPLE)."""
_MANUAL_INPUT_MODES = frozenset({0, 1, 3, 16})
_AUTOPILOT_MODES = frozenset({10, 15, 5, 11, 12, 6, 9, 8})

# MAV_RESULT
ACCEPTED, TEMPORARILY_REJECTED, DENIED, UNSUPPORTED, FAILED = 0, 1, 2, 3, 4
# MAV_SEVERITY
SEV_CRITICAL, SEV_WARNING, SEV_INFO = 2, 4, 6
# MAV_STATE
STATE_CALIBRATING, STATE_STANDBY, STATE_ACTIVE, STATE_CRITICAL = 2, 3, 4, 5

FS_THROTTLE, FS_GCS = 1, 2
FORCE_ARM, FORCE_ARM_DISARM = 2989, 21196
RADIO_TIMEOUT_S = 0.5
SWITCH_DEBOUNCE_S = 0.2
NUM_RC = 16
SITL_RC_NEUTRAL = {5: 1800, 6: 1000, 7: 1000, 8: 1800}
"""Neutral values of ArduPilot SITL's simulated receiver for ch5-8 (reference 6.2)."""
FN_STEERING, FN_THROTTLE = 26, 70


def pwm_to_angle_dz_trim(radio_in: int, rmin: int, trim: int, rmax: int, dz: int,
                         reversed_: bool, high: int) -> int:
    """ArduPilot `RC_Channel::pwm_to_angle_dz_trim` with its int16 cast and integer division."""
    r = radio_in - 65536 if radio_in >= 32768 else radio_in  # int16_t radio_in
    r = min(max(r, rmin), rmax)
    hi_t, lo_t = trim + dz, trim - dz
    mul = -1 if reversed_ else 1
    if rmax > hi_t and r > hi_t:
        return mul * int(high * (r - hi_t) / (rmax - hi_t))
    if lo_t > rmin and r < lo_t:
        return mul * int(high * (r - lo_t) / (lo_t - rmin))
    return 0


def pwm_from_angle(value: float, smin: int, trim: int, smax: int, reversed_: bool,
                   high: int) -> int:
    """ArduPilot `SRV_Channel::pwm_from_angle` (value clamped to +-high first)."""
    v = min(max(value, -high), high)
    if reversed_:
        v = -v
    if v > 0:
        return trim + int(v * (smax - trim) / high)
    return trim - int(-v * (trim - smin) / high)


def mode_switch_position(pwm: int) -> int | None:
    """6-position switch bands (RC_Channel::read_6pos_switch); None outside 800..2200."""
    if pwm <= 800 or pwm >= 2200:
        return None
    for i, edge in enumerate((1231, 1361, 1491, 1621, 1750)):
        if pwm < edge:
            return i
    return 5


class Autopilot:
    """ArduPilot Rover state: mode, arming, RC channels, failsafes, servo outputs."""

    def __init__(self, params: Mapping[str, float], now_s: float = 0.0):
        self.params = params
        self.mode = MANUAL
        self.armed = False
        self.texts: list[tuple[int, str]] = []
        self.override = [0] * NUM_RC
        self.override_t = [0.0] * NUM_RC
        self.new_overrides = False
        self.last_frame_s = 0.0
        self.radio_in = [0] * NUM_RC
        self.last_rc_s: float | None = None
        self.gcs_seen_s: float | None = None
        self.fs_bits = 0
        self.fs_triggered = 0
        self.fs_start_s = 0.0
        self.steering = 0.0  # -4500..4500 (cdeg-like units of the steering channel)
        self.throttle = 0.0  # -100..100 %
        self.servo = [0] * NUM_RC
        self.overrides_accepted = 0
        self.overrides_rejected = 0
        self.reload()
        self.radio_in = self._neutral[:]
        self.sw_pos = self._switch_pos()
        self.sw_debounce_pos = self.sw_pos
        self.sw_edge_s = now_s
        self.mode = int(self.p("INITIAL_MODE")) if int(self.p("INITIAL_MODE")) in SIMULATED_MODES \
            else MANUAL
        if int(self.p("ARMING_REQUIRE")) == 0:
            self.armed = True
        self._compute_outputs()

    # -- parameters ------------------------------------------------------------------------
    def p(self, name: str) -> float:
        return self.params[name]

    def reload(self) -> None:
        """Re-read the RC/servo configuration from the parameters (after a PARAM_SET)."""
        p = self.params
        self._rc = [(int(p[f"RC{c}_MIN"]), int(p[f"RC{c}_TRIM"]), int(p[f"RC{c}_MAX"]),
                     int(p[f"RC{c}_DZ"]), bool(p[f"RC{c}_REVERSED"])) for c in range(1, 17)]
        self._neutral = [SITL_RC_NEUTRAL.get(c, self._rc[c - 1][1]) for c in range(1, 17)]
        self._srv = [(int(p[f"SERVO{c}_MIN"]), int(p[f"SERVO{c}_TRIM"]), int(p[f"SERVO{c}_MAX"]),
                      bool(p[f"SERVO{c}_REVERSED"]), int(p[f"SERVO{c}_FUNCTION"]))
                     for c in range(1, 17)]
        self._steer_srv = [i for i, sv in enumerate(self._srv) if sv[4] == FN_STEERING]
        self._thr_srv = [i for i, sv in enumerate(self._srv) if sv[4] == FN_THROTTLE]
        self._steer_ch = min(max(int(p["RCMAP_ROLL"]), 1), 16) - 1
        self._thr_ch = min(max(int(p["RCMAP_THROTTLE"]), 1), 16) - 1
        self._mode_ch = int(p["MODE_CH"]) - 1

    def _switch_pos(self) -> int | None:
        if not 0 <= self._mode_ch < NUM_RC:
            return None
        return mode_switch_position(self.radio_in[self._mode_ch])

    def text(self, severity: int, msg: str) -> None:
        self.texts.append((severity, msg))

    # -- RC input --------------------------------------------------------------------------
    def handle_rc_override(self, sysid: int, chans, now_s: float) -> bool:
        """RC_CHANNELS_OVERRIDE (`chans`: 18 raw values); True if obeyed (sysid check)."""
        if sysid != int(self.p("SYSID_MYGCS")):
            self.overrides_rejected += 1
            return False
        for i in range(8):
            v = int(chans[i])
            if v != 65535:
                self._set_override(i, v, now_s)
        for i in range(8, NUM_RC):
            v = int(chans[i]) if i < len(chans) else 0
            if v == 0 or v == 65535:
                continue
            self._set_override(i, 0 if v == 65534 else v, now_s)
        self.gcs_seen_s = now_s
        self.overrides_accepted += 1
        return True

    def handle_manual_control(self, sysid: int, y: int, z: int, now_s: float) -> bool:
        """MANUAL_CONTROL from the GCS sysid (GCS_MAVLINK_Rover::handle_manual_control_axes):
        y drives the steering channel, z the throttle channel, each -1000..1000 mapped onto
        RCn_MIN..RCn_MAX as an RC override; 0 releases the channel, INT16_MAX leaves it."""
        if sysid != int(self.p("SYSID_MYGCS")):
            self.overrides_rejected += 1
            return False
        for ch, v in ((self._steer_ch, int(y)), (self._thr_ch, int(z))):
            if v == 32767:
                continue
            pwm = 0
            if v != 0:
                rmin, _, rmax, _, _ = self._rc[ch]
                pwm = int(rmin + (rmax - rmin) * (v + 1000) / 2000)
            self._set_override(ch, pwm, now_s)
        self.gcs_seen_s = now_s
        return True

    def handle_gcs_heartbeat(self, sysid: int, now_s: float) -> None:
        if sysid == int(self.p("SYSID_MYGCS")):
            self.gcs_seen_s = now_s

    def _set_override(self, i: int, v: int, now_s: float) -> None:
        self.override[i] = v
        self.override_t[i] = now_s
        self.new_overrides = True
        self.last_frame_s = now_s

    def has_override(self, i: int, now_s: float) -> bool:
        if self.override[i] == 0:
            return False
        timeout = self.p("RC_OVERRIDE_TIME")
        if timeout < 0:
            return True
        if timeout == 0:
            return False
        return now_s - self.override_t[i] < timeout

    def clear_overrides(self) -> None:
        self.override = [0] * NUM_RC

    def control_in(self, ch: int, high: int) -> int:
        rmin, trim, rmax, dz, rev = self._rc[ch]
        return pwm_to_angle_dz_trim(self.radio_in[ch], rmin, trim, rmax, dz, rev, high)

    # -- modes -----------------------------------------------------------------------------
    def set_mode(self, number: int, reason: str = "gcs") -> bool:
        """Rover::set_mode: True if the vehicle is (now) in `number`."""
        number = int(number)
        if number == self.mode:
            return True
        if number not in MODE_NAMES:
            self.text(SEV_WARNING, f"No such mode {number & 0xFFFFFFFF}")
            return False
        if number not in SIMULATED_MODES:
            self.text(SEV_WARNING, "Flight mode change failed")
            return False
        self.mode = number
        return True

    @property
    def mode_name(self) -> str:
        return MODE_NAMES.get(self.mode, str(self.mode))

    def base_mode(self) -> int:
        bm = 1  # MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.mode in _MANUAL_INPUT_MODES or (self.p("STICK_MIXING") > 0
                                               and self.mode != INITIALISING):
            bm |= 64
        if self.mode in _AUTOPILOT_MODES:
            bm |= 8
        if self.armed and self.mode != INITIALISING:
            bm |= 128
        return bm

    def system_status(self) -> int:
        if self.fs_triggered:
            return STATE_CRITICAL
        if self.mode == INITIALISING:
            return STATE_CALIBRATING
        if self.mode == HOLD:
            return STATE_STANDBY
        return STATE_ACTIVE

    # -- arming ----------------------------------------------------------------------------
    def prearm_failures(self, now_s: float) -> list[str]:
        """ArduPilot-worded reasons the vehicle may not arm (empty: OK)."""
        out: list[str] = []
        check = int(self.p("ARMING_CHECK"))
        if check == 0:
            return out
        if self.mode in (RTL, SMART_RTL, INITIALISING):
            out.append("PreArm: Mode not armable")
        if check & 1 or check & 64:
            for label, ch in (("Steer", self._steer_ch), ("Throttle", self._thr_ch)):
                rmin, _, rmax, _, _ = self._rc[ch]
                if rmin > 1300:
                    out.append(f"PreArm: {label} radio min too high")
                if rmax < 1700:
                    out.append(f"PreArm: {label} radio max too low")
            rc_recent = self.last_rc_s is not None and now_s - self.last_rc_s <= 1.0
            if (int(self.p("RC_OPTIONS")) & 32) and rc_recent \
                    and self.control_in(self._thr_ch, 100) != 0:
                out.append(f"Arm: Throttle (RC{self._thr_ch + 1}) is not neutral")
        return out

    def arm_disarm(self, param1: float, param2: float, now_s: float) -> int:
        """MAV_CMD_COMPONENT_ARM_DISARM; returns the MAV_RESULT."""
        if param1 == 1:
            if self.armed:
                return ACCEPTED
            if int(param2) not in (FORCE_ARM, FORCE_ARM_DISARM):
                fails = self.prearm_failures(now_s)
                if fails:
                    for f in fails:
                        self.text(SEV_CRITICAL, f)
                    return FAILED
            self.armed = True
            self.text(SEV_INFO, "Throttle armed")
            self._compute_outputs()
            return ACCEPTED
        if param1 == 0:
            if not self.armed:
                return ACCEPTED  # as ArduPilot: already disarmed is success
            self.armed = False
            self.text(SEV_INFO, "Throttle disarmed")
            self._compute_outputs()
            return ACCEPTED
        return UNSUPPORTED

    # -- failsafes -------------------------------------------------------------------------
    def _failsafe_trigger(self, fs_type: int, label: str, on: bool, now_s: float) -> None:
        """Rover::failsafe_trigger (Rover/failsafe.cpp)."""
        old = self.fs_bits
        self.fs_bits = (self.fs_bits | fs_type) if on else (self.fs_bits & ~fs_type)
        if old == 0 and self.fs_bits != 0:
            self.fs_start_s = now_s
        if self.fs_triggered != 0 and self.fs_bits == 0:
            self.text(SEV_INFO, f"{label} Failsafe Cleared")
        self.fs_triggered &= self.fs_bits
        active_in_hold = int(self.p("FS_OPTIONS")) & 1
        if (self.fs_triggered == 0 and self.fs_bits != 0
                and now_s - self.fs_start_s > self.p("FS_TIMEOUT")
                and self.mode != RTL and (self.mode != HOLD or active_in_hold)):
            self.fs_triggered = self.fs_bits
            self.text(SEV_WARNING, f"{label} Failsafe")
            self.clear_overrides()
            action = int(self.p("FS_ACTION"))
            if action == 5:
                if self.armed:
                    self.armed = False
                    self.text(SEV_INFO, "Throttle disarmed")
            elif action != 0:
                # Rover/failsafe.cpp: RTL, SmartRTL (falling back to RTL or HOLD), Loiter
                # (falling back to HOLD), else HOLD; here each of them stops the vehicle
                target = {1: RTL, 3: SMART_RTL, 4: SMART_RTL, 6: 5}.get(action, HOLD)
                if not self.set_mode(target, "failsafe"):
                    self.set_mode(HOLD, "failsafe")

    # -- the loop --------------------------------------------------------------------------
    def update(self, now_s: float) -> None:
        """One autopilot loop at boot time `now_s`: RC read, failsafes, mode switch, outputs."""
        new_input = self.new_overrides
        self.new_overrides = False
        p = self.params
        ignore_ovr = int(p["RC_OPTIONS"]) & 2
        timeout = p["RC_OVERRIDE_TIME"]
        ovr, ovr_t, neutral, radio = self.override, self.override_t, self._neutral, self.radio_in
        for i in range(NUM_RC):  # inlined has_override (this runs every physics step)
            v = ovr[i]
            if v and not ignore_ovr and timeout != 0 and (timeout < 0
                                                          or now_s - ovr_t[i] < timeout):
                radio[i] = v
            else:
                radio[i] = neutral[i]
        if new_input:
            # the frame's receipt time (ArduPilot stamps it at the next 50 Hz RC read; the
            # receipt time keeps the 0.5 s radio timeout exact at any loop rate)
            self.last_rc_s = self.last_frame_s
        # the link-loss stop cannot be switched off: FS_THR_ENABLE 0 disables only the
        # low-throttle (FS_THR_VALUE) check, never "no RC frame for 0.5 s" (safety rule)
        lost = self.last_rc_s is not None and now_s - self.last_rc_s > RADIO_TIMEOUT_S
        if int(self.p("FS_THR_ENABLE")) or lost:
            failed = lost or (int(self.p("FS_THR_ENABLE")) != 0
                              and self.radio_in[self._thr_ch] < self.p("FS_THR_VALUE"))
            self._failsafe_trigger(FS_THROTTLE, "Radio", failed, now_s)
        elif self.fs_bits & FS_THROTTLE:
            self._failsafe_trigger(FS_THROTTLE, "Radio", False, now_s)
        if int(self.p("FS_GCS_ENABLE")) and self.gcs_seen_s is not None:
            failed = now_s - self.gcs_seen_s > self.p("FS_GCS_TIMEOUT")
            self._failsafe_trigger(FS_GCS, "GCS", failed, now_s)
        elif self.fs_bits & FS_GCS:
            self._failsafe_trigger(FS_GCS, "GCS", False, now_s)
        if self.last_rc_s is not None:
            self._read_mode_switch(now_s)
        self._compute_outputs()

    def _read_mode_switch(self, now_s: float) -> None:
        pos = self._switch_pos()
        if pos is None:
            return
        if pos == self.sw_pos:
            self.sw_debounce_pos = pos
            return
        if self.sw_debounce_pos != pos:
            self.sw_debounce_pos = pos
            self.sw_edge_s = now_s
        elif now_s - self.sw_edge_s >= SWITCH_DEBOUNCE_S:
            self.sw_pos = pos
            self.set_mode(int(self.p(f"MODE{pos + 1}")), "rc")

    def _compute_outputs(self) -> None:
        if self.mode in PILOT_MODES and not (self.fs_bits & FS_THROTTLE):
            self.steering = float(self.control_in(self._steer_ch, 4500))
            self.throttle = float(self.control_in(self._thr_ch, 100))
        else:  # HOLD, the navigation modes, and pilot modes in radio failsafe: outputs zero
            self.steering = 0.0
            self.throttle = 0.0
        # disarmed: trim on both outputs (the brief's rule; ArduPilot itself keeps throttle at
        # trim, or no pulse with MOT_SAFE_DISARM, and would still move the steering servo)
        thr = self.throttle if self.armed else 0.0
        steer = self.steering if self.armed else 0.0
        safe_disarm = int(self.p("MOT_SAFE_DISARM")) and not self.armed
        servo = self.servo
        for i in range(NUM_RC):
            servo[i] = 0  # SERVOn_FUNCTION 0 (disabled) outputs no pulse
        for i in self._steer_srv:
            smin, trim, smax, rev, _ = self._srv[i]
            servo[i] = pwm_from_angle(steer, smin, trim, smax, rev, 4500)
        for i in self._thr_srv:
            smin, trim, smax, rev, _ = self._srv[i]
            servo[i] = 0 if safe_disarm else pwm_from_angle(thr, smin, trim, smax, rev, 100)

    def output_pwm(self, function: int, default: float) -> float:
        """PWM of the first SERVOn with `function` (default when none is assigned)."""
        idx = self._steer_srv if function == FN_STEERING else \
            self._thr_srv if function == FN_THROTTLE else \
            [i for i, s in enumerate(self._srv) if s[4] == function]
        return float(self.servo[idx[0]]) if idx else default

    @property
    def vfr_throttle(self) -> int:
        return int(self.throttle if self.armed else 0)
