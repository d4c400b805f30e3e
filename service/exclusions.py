"""The diagnosis side of sensor exclusion: commands that bring the estimator's exclusions to
what the alerts want, reconciled with every estimate.

The estimator is the single source of truth: each estimate lists the excluded sensors and
when each exclusion's lease lapses (message time). For each sensor, on each estimate:

* wanted out and not excluded: send `exclude`;
* excluded and not wanted, or wanted but making room for a stronger alert (below): send
  `restore` (only ever for a sensor the estimator excludes);
* wanted out, excluded, and its lease lapses within `renew_before_s` (default half the
  lease): send `exclude` again, which renews the lease to `lease_s` from now.

An exclusion the estimator would refuse because it would leave fewer than two valid reference
vectors (its guard, flight software) is not asked for while that holds: the estimate says
which sensors have readings, and the commands sent on the same estimate count as made (the
restores go first, so the estimator has applied them when the exclusions arrive), as does an
exclusion on its way (unanswered, or acknowledged and not yet in the estimate). A sensor
without a valid reading is not asked out either: out of the filter already, it would hold a
place a sensor that reads may need.

Where the alerts want more sensors out than can go, the strongest go: the wanted sensors are
ranked by their alert's `strength` (its strongest evidence against the threshold since it
opened; for a learned bundle, the isolator's probability over ½), and those opened on one
sample come in the isolator's order, so a sun sensor blinded by a reflection, which pulls the
estimate until the horizon sensor fails its test too, goes before the horizon sensor
(excluded in SENSORS order, the horizon sensor went and the sun sensor, refused, stayed in
the filter). A sensor out, or asked out and waiting for a retry, counts `room_margin` times
its strength, so that alerts of like strength do not trade places; a stronger alert by more
than that margin, opened within `room_steps` samples of the weaker one (a fault's onset),
makes room, the weaker sensor restored first and the stronger asked out after it. A weak
alert on the magnetometer had opened one sample before the sun sensor's during a reflection
and held the one exclusion the attitude allowed, the sun sensor staying in the filter: 4.6 deg
mean error over the 5-orbit pass, 0.13 deg with room made.
The estimator decides; this only spares it the asking.

A command stays pending until an estimate shows its effect. Unanswered (`no_reply`), the same
command (same id, so the estimator applies it once) is sent again on the next estimate until
it expires; refused, or acknowledged but not seen in effect, a new one goes out after
`retry_after_s`. Times are message times (the estimate's `time`), so a lock-step run issues the
same commands at the same samples whatever the machine is doing, and neither a dead diagnosis
(leases lapse) nor a restarted estimator (its exclusions are gone from its estimates, so they
are sent again) leaves the satellite with the wrong sensor set for longer than a lease.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime, timezone
from typing import Callable

from fdir.telemetry import SENSORS

VECTORS_NEEDED = 2
ROOM_MARGIN = 1.25
ROOM_STEPS = 5


RENEWAL = "lease renewal"
"""How a renewal's reason begins: routine while a fault lasts, so logged at debug level."""


def is_renewal(command: dict) -> bool:
    return str(command.get("reason", "")).startswith(RENEWAL)


def posix(text: str) -> float:
    return datetime.fromisoformat(text).timestamp()


def iso(seconds: float) -> str:
    return datetime.fromtimestamp(seconds, timezone.utc).isoformat().replace("+00:00", "Z")


@dataclass
class _Pending:
    command: dict
    sent_at: float
    expires_at: float
    status: str | None = None  # None (not answered yet), ack, refused, no_reply


class Exclusions:
    def __init__(self, satellite: str, session: str, new_id: Callable[[], str],
                 lease_s: float = 60.0, renew_before_s: float | None = None,
                 retry_after_s: float = 5.0, room_margin: float = ROOM_MARGIN,
                 room_steps: int = ROOM_STEPS):
        renew_before_s = lease_s / 2.0 if renew_before_s is None else renew_before_s
        if not 0.0 < renew_before_s < lease_s:
            raise ValueError("need 0 < renew_before_s < lease_s")
        self.satellite = satellite
        self.session = session
        self.new_id = new_id
        self.lease_s = lease_s
        self.renew_before_s = renew_before_s
        self.retry_after_s = retry_after_s
        self.room_margin = room_margin
        self.room_steps = room_steps
        self.pending: dict[str, _Pending] = {}

    def reconcile(self, estimate: dict, wanted: dict, model_version: str) -> list[dict]:
        """Commands to send after this estimate. `wanted` maps a sensor to its open alert
        (alert_id, reason, strength), in the order the alerts opened."""
        excluded = estimate["excluded"]
        if not wanted and not excluded and not self.pending:
            return []
        leases = estimate["leases"]
        now = posix(estimate["time"])
        target, displaced = self._target(estimate, wanted, now)
        commands = []
        # restores first: the estimator's guard counts the exclusions in force when an
        # exclusion arrives, so a sensor making room must be back before the one it makes
        # room for is asked out
        restores = [s for s in SENSORS if s in excluded and s not in target]
        for sensor in (*restores, *target):
            pending = self.pending.get(sensor)
            if sensor in target and sensor in excluded:
                if pending is not None and pending.command["action"] == "restore":
                    # a restore on its way, now unwanted: it lands, and this takes it back
                    action, why = "exclude", wanted[sensor].reason
                elif sensor in leases and posix(leases[sensor]) - now > self.renew_before_s:
                    self.pending.pop(sensor, None)
                    continue
                else:
                    action, why = "exclude", f"{RENEWAL}: alert {wanted[sensor].alert_id} open"
            elif sensor in target:
                action, why = "exclude", wanted[sensor].reason
            elif sensor in displaced:
                action, why = "restore", (f"making room for {', '.join(displaced[sensor])}, "
                                          "whose alert is stronger")
            else:
                action, why = "restore", "no open alert wants it excluded"
            due = "new" if pending is None else self._due(pending, action, now)
            if due == "wait":
                continue
            if due == "again":
                # sent again, and awaited again: the samples decided before its answer (a
                # sender thread waits on it) must not send it once more each
                pending.status = None
                commands.append(pending.command)
                continue
            alert = wanted.get(sensor)
            command = {
                "command_id": self.new_id(), "satellite": self.satellite,
                "session": self.session, "source": estimate["source"], "sensor": sensor,
                "action": action, "reason": why,
                "alert_id": alert.alert_id if alert is not None else None,
                "model_version": model_version, "issued_at": estimate["time"],
                "expires_at": iso(now + self.lease_s)}
            self.pending[sensor] = _Pending(command, now, now + self.lease_s)
            commands.append(command)
        for sensor in [s for s in self.pending if s not in target and s not in restores]:
            del self.pending[sensor]
        return commands

    def _due(self, pending: _Pending, action: str, now: float) -> str:
        """What the pending command of a sensor leaves to do for `action`: `wait` (for its
        answer, or for its retry after a refusal or an ack not yet seen in effect), `again`
        (unanswered and not expired: send the same command) or `new`."""
        if pending.command["action"] != action:
            return "new"
        if pending.status is None:
            return "wait"
        if pending.status == "no_reply":
            return "again" if now < pending.expires_at else "new"
        return "wait" if now - pending.sent_at < self.retry_after_s else "new"

    def _target(self, estimate: dict, wanted: dict, now: float) -> tuple[list, dict]:
        """The wanted sensors to have out, and the held ones that make room, each with the
        sensors it makes room for.

        Held: out, or asked out and waiting (for the answer, or for the retry after a
        refusal). An exclusion on its way (not answered, or acknowledged and not yet in the
        estimate) stays, and counts as made, and so does a held one whose alert opened more
        than `room_steps` samples ago: alerts that open together at a fault's onset, where
        the culprit pulls the estimate until other sensors fail their tests too, are ranked
        against each other, but an alert that opens later, with the estimate made without
        the sensor out, says nothing against that sensor (a 6 deg magnetometer bias, out on
        its windowed test, lost its place to a sun sensor alert 10 s later, stronger on one
        gross reading, and came back into the filter). The others are ranked by alert
        strength, a held sensor counting `room_margin` times its own, so that two alerts of
        like strength do not trade places every sample; ties to the held sensor, then in
        the order the alerts opened. Each goes if the attitude stays fixed without it and
        those before it, and a newcomer only with a valid reading (out of the filter already,
        it would take the place of a sensor that reads); a held one also stays while only
        held ones are before it, whatever the guard would say, as before a stronger alert
        came. A held sensor that does not stay makes room: restored if out, else not asked
        for again."""
        excluded = estimate["excluded"]
        fixed, held = [], set()
        for sensor in wanted:
            pending = self.pending.get(sensor)
            if pending is not None and pending.command["action"] == "exclude" and (
                    sensor not in excluded and self._due(pending, "exclude", now) != "new"):
                if pending.status == "refused":
                    held.add(sensor)
                else:
                    fixed.append(sensor)  # on its way
            elif sensor in excluded and (pending is None or pending.command["action"] != "restore"
                                         or self._due(pending, "restore", now) == "new"):
                held.add(sensor)
        # past its first room_steps samples an alert out stays out (below)
        fixed += [s for s in wanted if s in held and wanted[s].age > self.room_steps]
        ranked = sorted((s for s in wanted if s not in fixed), key=lambda s: (
            -wanted[s].strength * (self.room_margin if s in held else 1.0), s not in held))
        innovations = estimate["innovations"]
        target, displaced = list(fixed), {}
        for sensor in ranked:
            if sensor in held and held.issuperset(target[len(fixed):]):
                target.append(sensor)
            elif ((sensor in held or innovations.get(sensor, {}).get("valid"))
                  and self._observable_without(estimate, {*target, sensor})):
                target.append(sensor)
            elif sensor in held:
                displaced[sensor] = [s for s in target[len(fixed):] if s not in held]
        return target, displaced

    @staticmethod
    def _observable_without(estimate: dict, out: set) -> bool:
        """Whether the valid readings of the sensors not in `out` still fix the attitude."""
        vectors = sum(2 if s == "star_tracker" else 1 for s, entry in
                      estimate["innovations"].items() if entry["valid"] and s not in out)
        return vectors >= VECTORS_NEEDED

    def on_reply(self, command: dict, reply: dict | None):
        """The estimator's answer (None: no reply in time)."""
        pending = self.pending.get(command["sensor"])
        if pending is not None and pending.command["command_id"] == command["command_id"]:
            pending.status = "no_reply" if reply is None else reply["status"]
