"""The diagnosis side of sensor exclusion: commands that bring the estimator's exclusions to
what the alerts want, reconciled with every estimate.

The estimator is the single source of truth: each estimate lists the excluded sensors and
when each exclusion's lease lapses (message time). For each sensor, on each estimate:

* wanted out and not excluded: send `exclude`;
* excluded and not wanted: send `restore` (only ever for a sensor the estimator excludes);
* wanted out, excluded, and its lease lapses within `renew_before_s` (default half the
  lease): send `exclude` again, which renews the lease to `lease_s` from now.

An exclusion the estimator would refuse because it would leave fewer than two valid reference
vectors (its guard, flight software) is not asked for while that holds: the estimate says
which sensors have readings, and the exclusions asked for on the same estimate count as made.
Where the alerts want more sensors out than can go, the first wanted goes: `wanted` comes in
the order the alerts opened, and of those opened on one sample the isolator's most probable
sensor first (a sun sensor blinded by a reflection pulls the estimate, and the horizon sensor
then fails its test too; excluded in SENSORS order, the horizon sensor went and the sun
sensor, refused, stayed in the filter). A wanted sensor whose exclusion waits for its answer,
or for its retry after a refusal, keeps its place.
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
                 retry_after_s: float = 5.0):
        renew_before_s = lease_s / 2.0 if renew_before_s is None else renew_before_s
        if not 0.0 < renew_before_s < lease_s:
            raise ValueError("need 0 < renew_before_s < lease_s")
        self.satellite = satellite
        self.session = session
        self.new_id = new_id
        self.lease_s = lease_s
        self.renew_before_s = renew_before_s
        self.retry_after_s = retry_after_s
        self.pending: dict[str, _Pending] = {}

    def reconcile(self, estimate: dict, wanted: dict, model_version: str) -> list[dict]:
        """Commands to send after this estimate. `wanted` maps a sensor to its open alert
        (alert_id, reason)."""
        excluded = estimate["excluded"]
        if not wanted and not excluded and not self.pending:
            return []
        leases = estimate["leases"]
        now = None  # message time, parsed once, when needed
        commands = []
        # out, or wanted out and asked for (on an earlier estimate, or on this one)
        leaving = set(excluded) | {sensor for sensor, p in self.pending.items()
                                   if sensor in wanted and p.command["action"] == "exclude"}
        for sensor in (*wanted, *(s for s in SENSORS if s not in wanted)):
            want, have = sensor in wanted, sensor in excluded
            if want and have:
                now = now or posix(estimate["time"])
                if sensor in leases and posix(leases[sensor]) - now > self.renew_before_s:
                    self.pending.pop(sensor, None)
                    continue
                action, why = "exclude", f"{RENEWAL}: alert {wanted[sensor].alert_id} open"
            elif want:
                action, why = "exclude", wanted[sensor].reason
            elif have:
                action, why = "restore", "no open alert wants it excluded"
            else:
                self.pending.pop(sensor, None)
                continue
            pending = self.pending.get(sensor)
            if pending is not None and pending.command["action"] == action:
                if pending.status is None:
                    continue  # not answered yet
                now = now or posix(estimate["time"])
                if pending.status == "no_reply":
                    if now < pending.expires_at:
                        # sent again, and awaited again: the samples decided before its
                        # answer (a sender thread waits on it) must not send it once more each
                        pending.status = None
                        commands.append(pending.command)
                        continue
                elif now - pending.sent_at < self.retry_after_s:
                    continue
            if want and not have and not self._observable_without(estimate, leaving | {sensor}):
                self.pending.pop(sensor, None)
                continue
            if action == "exclude":
                leaving.add(sensor)
            now = now or posix(estimate["time"])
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
        return commands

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
