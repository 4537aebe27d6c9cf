"""Per-servo calibration: joint angle <-> PWM pulse, and the safe pulse range of every servo.

Hobby servos have no position feedback, so calibration is open loop (SPEC section 6): for each
joint, the pulse that puts it at a known angle, the slope (us per rad, negative when the servo
turns against the URDF axis) and the safe min/max pulse measured on the assembled arm; for the
gripper, the pulses for open and closed. It is one JSON file:

    {"version": 1, "oscillator_hz": 25000000,
     "joints": [{"name": "j1", "channel": 0, "ref_angle_rad": 0.0, "pulse_at_ref_us": 1500,
                 "us_per_rad": 636.6, "min_us": 600, "max_us": 2400, "slew_us_per_tick": 20}, ...],
     "gripper": {"channel": 6, "open_us": 1200, "closed_us": 1800, "slew_us_per_tick": 40}}

Write it with
    python deploy/calibration.py default --out calibration.json          # nominal values
    python deploy/calibration.py jog --port /dev/ttyACM0 --out calibration.json
The jog command moves one servo at a time with the keyboard: mark the pulse at 0 rad and at
+90 deg (the slope), then the safe min and max; see `Jogger`.
This file knows nothing of IK or policies; the serial link is used only by the jog command.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys

import numpy as np

if __package__ in (None, ""):
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

HARD_MIN_US, HARD_MAX_US = 400, 2700  # the firmware's hard bounds (protocol.h)
NOMINAL_US_PER_RAD = 2000.0 / math.pi  # 500..2500 us over 180 degrees
JOINT_NAMES = ("j1", "j2", "j3", "j4", "j5", "j6")


@dataclasses.dataclass(frozen=True)
class ServoCal:
    name: str
    channel: int
    ref_angle_rad: float
    pulse_at_ref_us: float
    us_per_rad: float
    min_us: int
    max_us: int
    slew_us_per_tick: int = 20

    def check(self):
        if not HARD_MIN_US <= self.min_us < self.max_us <= HARD_MAX_US:
            raise ValueError(f"servo {self.name}: need {HARD_MIN_US} <= min_us < max_us <= {HARD_MAX_US} "
                             f"(the firmware's hard bounds), got min_us={self.min_us}, max_us={self.max_us}")
        if abs(self.us_per_rad) < 50 or abs(self.us_per_rad) > 5000:
            raise ValueError(f"servo {self.name}: us_per_rad={self.us_per_rad} is not a servo slope "
                             f"(a 180-degree servo is about {NOMINAL_US_PER_RAD:.0f}); re-run the jog calibration")
        if not 1 <= self.slew_us_per_tick <= 1000:
            raise ValueError(f"servo {self.name}: slew_us_per_tick={self.slew_us_per_tick} must be 1..1000")

    def angle_to_us(self, angle: float) -> float:
        return self.pulse_at_ref_us + self.us_per_rad * (angle - self.ref_angle_rad)

    def us_to_angle(self, us: float) -> float:
        return self.ref_angle_rad + (us - self.pulse_at_ref_us) / self.us_per_rad

    def angle_range(self) -> tuple[float, float]:
        a, b = self.us_to_angle(self.min_us), self.us_to_angle(self.max_us)
        return min(a, b), max(a, b)


@dataclasses.dataclass(frozen=True)
class GripperCal:
    channel: int
    open_us: int
    closed_us: int
    slew_us_per_tick: int = 40

    def check(self):
        for v in (self.open_us, self.closed_us):
            if not HARD_MIN_US <= v <= HARD_MAX_US:
                raise ValueError(f"gripper pulse {v} us is outside the firmware's {HARD_MIN_US}..{HARD_MAX_US}")
        if self.open_us == self.closed_us:
            raise ValueError("gripper open_us == closed_us: mark two different pulses")

    def to_us(self, g: float) -> float:
        """g: 1 open .. 0 closed."""
        return self.closed_us + float(np.clip(g, 0.0, 1.0)) * (self.open_us - self.closed_us)

    def from_us(self, us: float) -> float:
        return float((us - self.closed_us) / (self.open_us - self.closed_us))


@dataclasses.dataclass(frozen=True)
class Calibration:
    joints: tuple  # ServoCal x 6, in chain order
    gripper: GripperCal
    oscillator_hz: int = 25_000_000

    def __post_init__(self):
        for s in self.joints:
            s.check()
        self.gripper.check()
        chans = [s.channel for s in self.joints] + [self.gripper.channel]
        if sorted(chans) != list(range(len(chans))):
            raise ValueError(f"servo channels must be 0..{len(chans) - 1}, each once; got {chans}")
        if not 20_000_000 <= self.oscillator_hz <= 30_000_000:
            raise ValueError(f"oscillator_hz={self.oscillator_hz}: PCA9685 oscillators run 23-27 MHz")

    # ------------------------------------------------------------------ conversions
    def joint_range(self) -> tuple[np.ndarray, np.ndarray]:
        r = np.array([s.angle_range() for s in self.joints])
        return r[:, 0], r[:, 1]

    def to_pulses(self, q, gripper: float) -> tuple[np.ndarray, tuple]:
        """Joint angles + gripper -> 7 pulses (us, uint16, by channel) clipped to each servo's
        safe range; also the indices of the joints whose pulse was clipped."""
        q = np.asarray(q, dtype=np.float64)
        if q.shape != (len(self.joints),):
            raise ValueError(f"expected {len(self.joints)} joint angles, got shape {q.shape}")
        pulses = np.zeros(len(self.joints) + 1, dtype=np.float64)
        clipped = []
        for i, s in enumerate(self.joints):
            us = s.angle_to_us(q[i])
            c = min(max(us, s.min_us), s.max_us)
            if abs(c - us) > 0.5:
                clipped.append(i)
            pulses[s.channel] = c
        pulses[self.gripper.channel] = self.gripper.to_us(gripper)
        return np.rint(pulses).astype(np.uint16), tuple(clipped)

    def from_pulses(self, pulses) -> tuple[np.ndarray, float]:
        pulses = np.asarray(pulses, dtype=np.float64)
        q = np.array([s.us_to_angle(pulses[s.channel]) for s in self.joints])
        return q, self.gripper.from_us(pulses[self.gripper.channel])

    def limits(self) -> list[tuple[int, int, int]]:
        """(min_us, max_us, slew_us_per_tick) per channel, for the firmware's SET_LIMITS."""
        out = [None] * (len(self.joints) + 1)
        for s in self.joints:
            out[s.channel] = (int(s.min_us), int(s.max_us), int(s.slew_us_per_tick))
        g = self.gripper
        out[g.channel] = (min(g.open_us, g.closed_us), max(g.open_us, g.closed_us), g.slew_us_per_tick)
        return out

    # ------------------------------------------------------------------ files
    def to_json(self) -> dict:
        return {"version": 1, "oscillator_hz": int(self.oscillator_hz),
                "joints": [dataclasses.asdict(s) for s in self.joints],
                "gripper": dataclasses.asdict(self.gripper)}

    @classmethod
    def from_json(cls, d: dict) -> "Calibration":
        if d.get("version") != 1:
            raise ValueError(f"calibration version {d.get('version')!r} is not 1; rewrite it with "
                             f"`python deploy/calibration.py`")
        try:
            joints = tuple(ServoCal(**s) for s in d["joints"])
            grip = GripperCal(**d["gripper"])
        except (KeyError, TypeError) as e:
            raise ValueError(f"calibration file is missing or has unknown fields ({e}); see the "
                             f"layout in deploy/calibration.py") from None
        if len(joints) != len(JOINT_NAMES):
            raise ValueError(f"calibration has {len(joints)} joints, the arm has {len(JOINT_NAMES)}")
        return cls(joints, grip, int(d.get("oscillator_hz", 25_000_000)))

    @classmethod
    def load(cls, path: str) -> "Calibration":
        if not os.path.isfile(path):
            raise FileNotFoundError(f"no calibration file {path!r}: write one with "
                                    f"`python deploy/calibration.py default --out {path}` (nominal) "
                                    f"or `... jog --port PORT --out {path}` (measured)")
        with open(path) as f:
            return cls.from_json(json.load(f))

    def save(self, path: str) -> str:
        tmp = f"{path}.tmp-{os.getpid()}"
        with open(tmp, "w") as f:
            json.dump(self.to_json(), f, indent=2)
        os.replace(tmp, path)
        return path


def default_calibration() -> Calibration:
    """Nominal servos (1500 us at 0 rad, 500..2500 us over 180 deg), safe range 600..2400 us."""
    joints = tuple(ServoCal(n, i, 0.0, 1500.0, NOMINAL_US_PER_RAD, 600, 2400, 20)
                   for i, n in enumerate(JOINT_NAMES))
    return Calibration(joints, GripperCal(len(JOINT_NAMES), open_us=1200, closed_us=1800))


# ----------------------------------------------------------------------------- the jog procedure


class Jogger:
    """Keyboard-driven calibration of one servo at a time.

    Keys: '+'/'-' jog 10 us, ']'/'[' jog 50 us, 'z' mark the pulse at 0 rad, 'n' mark +90 deg,
    'l' mark the safe min, 'h' mark the safe max, 'o'/'c' mark gripper open/closed, Enter: next
    servo, 'q': abort. `send(pulses "7")` moves the arm (other channels hold their pulses).
    """

    STEP = {"+": 10, "-": -10, "]": 50, "[": -50}

    def __init__(self, send, start: Calibration | None = None):
        self.send = send
        self.cal = start or default_calibration()
        self.pulses = self.cal.to_pulses(np.zeros(len(JOINT_NAMES)), 1.0)[0].astype(int)

    def run(self, keys) -> Calibration:
        """keys: an iterator of single characters. Returns the new calibration."""
        joints = list(self.cal.joints)
        grip = self.cal.gripper
        for idx in range(len(JOINT_NAMES) + 1):
            chan = joints[idx].channel if idx < len(joints) else grip.channel
            marks = {}
            for k in keys:
                if k == "q":
                    raise KeyboardInterrupt("calibration aborted")
                if k in self.STEP:
                    self.pulses[chan] = int(np.clip(self.pulses[chan] + self.STEP[k], HARD_MIN_US, HARD_MAX_US))
                    self.send(self.pulses.copy())
                elif k in "znlhoc":
                    marks[k] = int(self.pulses[chan])
                elif k in ("\n", "\r"):
                    break
            if idx < len(joints):
                s = joints[idx]
                p0 = marks.get("z", s.pulse_at_ref_us)
                slope = (marks["n"] - p0) / (math.pi / 2) if "n" in marks else s.us_per_rad
                lo, hi = marks.get("l", s.min_us), marks.get("h", s.max_us)
                joints[idx] = dataclasses.replace(s, ref_angle_rad=0.0, pulse_at_ref_us=float(p0),
                                                  us_per_rad=float(slope), min_us=min(lo, hi), max_us=max(lo, hi))
                joints[idx].check()
            else:
                grip = dataclasses.replace(grip, open_us=marks.get("o", grip.open_us),
                                           closed_us=marks.get("c", grip.closed_us))
        return Calibration(tuple(joints), grip, self.cal.oscillator_hz)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description="write the arm's servo calibration file")
    sub = p.add_subparsers(dest="cmd", required=True)
    d = sub.add_parser("default", help="nominal values (check them before driving a real arm)")
    d.add_argument("--out", required=True)
    j = sub.add_parser("jog", help="measure each servo with the keyboard over the serial link")
    j.add_argument("--port", required=True)
    j.add_argument("--out", required=True)
    j.add_argument("--start", default=None, help="an existing calibration to refine")
    a = p.parse_args(argv)
    if a.cmd == "default":
        print(f"wrote {default_calibration().save(a.out)}")
        return 0
    from deploy.keyboard import KeyReader
    from deploy.protocol import open_arm_link

    start = Calibration.load(a.start) if a.start else default_calibration()
    print(Jogger.__doc__)
    with open_arm_link(a.port) as link, KeyReader() as keys:
        link.set_limits([(HARD_MIN_US, HARD_MAX_US, 20)] * (len(JOINT_NAMES) + 1))
        cal = Jogger(lambda pulses: link.set_targets([int(x) for x in pulses]), start).run(keys.blocking())
        link.relax()
    print(f"wrote {cal.save(a.out)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
