"""The diagnosis pipeline: a pure object fed one message at a time (live from Zenoh, or
offline from an MCAP file: the same code), one detector and alert machine per satellite.

Input that cannot be used is counted by reason and dropped: not_json, nan, schema (the
message's JSON Schema), key_mismatch (payload satellite differs from the key's), duplicate
(a sequence number seen already), out_of_order (older than the newest seen)."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import Callable

from fdir.models import DETECTORS
from fdir.simulator import telemetry

from .alerts import AlertMachine, AlertPolicy


@dataclass
class Output:
    events: list = field(default_factory=list)
    commands: list = field(default_factory=list)


class _Satellite:
    def __init__(self, satellite, detector, policy):
        self.detector = detector
        self.machine = AlertMachine(satellite, detector.model_version, policy)
        self.last_sequence = -1


class DiagnosisPipeline:
    def __init__(self, detector_factory: Callable = DETECTORS["innovation-chi2"],
                 policy: AlertPolicy | None = None):
        self.detector_factory = detector_factory
        self.policy = policy or AlertPolicy()
        self.satellites: dict[str, _Satellite] = {}
        self.dropped: Counter = Counter()
        self.samples = 0

    def feed(self, key: str, payload: bytes) -> Output:
        """One message from `key`; only estimate messages drive the detector."""
        out = Output()
        parsed = telemetry.parse_key(key)
        if parsed is None or parsed[1] != "estimate":
            return out
        satellite, kind = parsed
        try:
            message = telemetry.decode(kind, payload)
        except telemetry.DecodeError as exc:
            self.dropped[exc.reason] += 1
            return out
        if message["satellite"] != satellite:
            self.dropped["key_mismatch"] += 1
            return out
        sat = self.satellites.get(satellite)
        if sat is None:
            detector = self.detector_factory()
            sat = self.satellites[satellite] = _Satellite(satellite, detector, self.policy)
        seq = message["sequence"]
        if seq == sat.last_sequence:
            self.dropped["duplicate"] += 1
            return out
        if seq < sat.last_sequence:
            self.dropped["out_of_order"] += 1
            return out
        sat.last_sequence = seq
        self.samples += 1
        decision = sat.detector.update(message["innovations"])
        out.events, commands = sat.machine.step(message["t_s"], seq, decision)
        for command in commands:
            command.update(satellite=satellite, sequence=seq,
                           model_version=sat.detector.model_version)
        out.commands = commands
        return out
