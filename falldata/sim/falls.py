"""What counts as a fall: a non-foot contact with the world, confirmed by a loss of support.

A shank that grazes the floor in a deep recovery step, or a knee that brushes a trip
obstacle, is a contact but not a fall: the robot walks on. So the first non-foot contact
only opens a *confirmation window* of `window_s` (1 s). The end of the window decides:
the episode is a fall, with impact time T = that contact's sim step, unless the robot has
been *up* for the last `settle_s` (0.2 s) of the window. It is down in a state where

  * the pelvis is below `min_pelvis_height_m` (0.45 m), or
  * the pelvis is tilted more than `max_tilt_rad` (60 deg) from upright, or
  * a non-foot part still touches the world while the pelvis is below
    `resting_pelvis_height_m` (0.6 m): the robot rests on a knee, a hand or its trunk.

Otherwise the contact is recorded as a *contact event* (time, body, geom, peak force,
lowest pelvis height) of an episode that goes on, and the next non-foot contact opens a
new window.

Why the end of the window and not the first low point: the walking policy comes back
from remarkably deep excursions. Why the last 0.2 s and not the last instant: a robot
thrashing on the ground (stiff mismatched gains and a long delay) can be momentarily
airborne and upright at the window's end; on a 2,048-episode dataset, an instant test let
nine such contacts (pelvis down to 0.06 m) pass as recoveries. On a first look at 480 episodes, robots whose pelvis
dipped to 0.37-0.44 m after a knee contact (2.1 kN) or tilted past 60 deg stood at
0.74-0.83 m one second later; a "first drop below a threshold" rule called those falls.

Why these thresholds, from the G1's geometry (Menagerie model, default pose 0.78 m):
hip pitch joint 0.10 m below the pelvis origin, thigh ~0.33 m, shank 0.30 m, sole ~0.05 m.
Kneeling upright on both knees puts the pelvis at ~0.10 + 0.33 + ~0.04 (knee shell)
~0.47 m, kneeling on one knee a little higher; 0.45 m is below that, so a robot resting
lower than a kneel is down whatever touches the ground. A kneel itself is confirmed by the
third rule: the knee is still down with the pelvis below 0.6 m, well under the walking
height (0.72-0.78 m) and over the kneel. A part touching the world with the pelvis above
0.6 m is a robot leaning on an obstacle, not lying on the floor. 60 deg of pelvis tilt is
far beyond the policy's recovery steps. `bench/factor_rates.py` prints the pelvis height at
the end of the window of every fall.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class FallConfirmConfig:
    """Thresholds of fall confirmation (see module docstring for their justification)."""

    window_s: float = 1.0                 # after the first non-foot contact
    min_pelvis_height_m: float = 0.45     # pelvis origin above the ground plane
    max_tilt_rad: float = float(np.deg2rad(60.0))   # pelvis z axis from vertical
    resting_pelvis_height_m: float = 0.6  # below it, a part still touching the world = resting on it
    settle_s: float = 0.2                 # "up" at the window's end = up for this long before it


def pelvis_tilts_rad(quat_wxyz: np.ndarray) -> np.ndarray:
    """[n] angles between the pelvis z axis and the world vertical (rad), acos(R[2, 2]), of [n, 4]
    quaternions (the clip as maximum-then-minimum: np.clip's values without its dispatch)."""
    x, y = quat_wxyz[:, 1], quat_wxyz[:, 2]
    return np.arccos(np.minimum(np.maximum(1.0 - 2.0 * (x * x + y * y), -1.0), 1.0))


def pelvis_tilt_rad(quat_wxyz: np.ndarray) -> float:
    """pelvis_tilts_rad of one quaternion."""
    return float(pelvis_tilts_rad(np.asarray(quat_wxyz, dtype=np.float64)[None])[0])


@dataclass
class ContactEvent:
    """A non-foot contact with the world; `became_fall` when it was the start of a confirmed fall."""

    time_s: float                  # from episode start, sim-step resolution
    sim_step: int
    body: str
    geom: str | None
    peak_force_n: float = 0.0      # largest non-foot ground contact force in its window
    min_pelvis_height_m: float = float("inf")
    became_fall: bool = False
    confirmed_by: str | None = None   # "pelvis_height", "tilt", "resting_contact"

    def to_json(self) -> dict:
        return {"time_s": self.time_s, "sim_step": self.sim_step, "body": self.body, "geom": self.geom,
                "peak_force_n": round(float(self.peak_force_n), 3),
                "min_pelvis_height_m": round(float(self.min_pelvis_height_m), 4),
                "became_fall": self.became_fall, "confirmed_by": self.confirmed_by}


@dataclass
class FallConfirmer:
    """Per-episode state machine: no contact -> window open -> fall confirmed, or back to no contact.

    The simulator calls `open` at the sim step of a non-foot contact (when `is_open` is
    False and no fall is confirmed) and `update` once per control step with the state at
    its end; the first update at or after the window's end decides, from the last time
    the robot was down (`down_reason`). `events` holds every
    contact, the fall's own last.
    """

    config: FallConfirmConfig = field(default_factory=FallConfirmConfig)
    events: list[ContactEvent] = field(default_factory=list)
    pending: ContactEvent | None = None
    fall: ContactEvent | None = None
    _last_down: tuple[float, str] | None = field(default=None, repr=False)   # (time s, reason) in the window

    @property
    def is_open(self) -> bool:
        return self.pending is not None

    def open(self, sim_step: int, sim_dt_s: float, body: str, geom: str | None) -> None:
        self._last_down = None
        self.pending = ContactEvent(time_s=sim_step * sim_dt_s, sim_step=sim_step, body=body, geom=geom)

    def update(self, time_s: float, pelvis_height_m: float, tilt_rad: float, nonfoot_contact: bool,
               nonfoot_force_n: float = 0.0) -> str | None:
        """Advance the open window with the state at `time_s`; returns "fall", "recovered" or None."""
        event = self.pending
        if event is None:
            return None
        event.peak_force_n = max(event.peak_force_n, float(nonfoot_force_n))
        event.min_pelvis_height_m = min(event.min_pelvis_height_m, float(pelvis_height_m))
        c = self.config
        reason = self.down_reason(pelvis_height_m, tilt_rad, nonfoot_contact)
        if reason is not None:
            self._last_down = (time_s, reason)
        if time_s < event.time_s + c.window_s - 1e-9:
            return None
        last_down, self._last_down = self._last_down, None
        if last_down is None or time_s - last_down[0] >= c.settle_s - 1e-9:
            self.pending = None
            self.events.append(event)
            return "recovered"
        event.became_fall, event.confirmed_by = True, last_down[1]
        self.pending, self.fall = None, event
        self.events.append(event)
        return "fall"

    def down_reason(self, pelvis_height_m: float, tilt_rad: float, nonfoot_contact: bool) -> str | None:
        """Why the robot is down in this state (a loss of support), or None if it is up."""
        c = self.config
        if pelvis_height_m < c.min_pelvis_height_m:
            return "pelvis_height"
        if tilt_rad > c.max_tilt_rad:
            return "tilt"
        if nonfoot_contact and pelvis_height_m < c.resting_pelvis_height_m:
            return "resting_contact"
        return None

    def close_unresolved(self) -> None:
        """At the episode's last step: a window still open is kept as a contact event, not a fall."""
        if self.pending is not None:
            self.events.append(self.pending)
            self.pending = None
