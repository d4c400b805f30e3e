"""Which messages of one stream (one key, as a receiver sees it) to take, by session, sequence
and time.

Within the current session the sequence must grow (a repeat is a duplicate, an older one is
out of order) by at most `max_sequence_gap`, and the time may not run back nor jump more than
`max_time_gap_s` ahead. A message of another session starts a new session (its sender
restarted: sequence and time may begin again) unless its time is more than `max_time_gap_s`
ahead of the current one; a session once replaced stays retired, so two senders that claim the
same stream cannot take turns. A message may also name the time base it is on (a derived
stream's source session: an estimator's estimates begin again at t = 0 when the satellite
restarts its pass, within the estimator's one session): on a new time base, time may run
back. The first message of a stream is taken as it is. Refusals are returned as a reason,
for the caller to count.
"""

from __future__ import annotations

from collections import OrderedDict

DUPLICATE = "duplicate"
OUT_OF_ORDER = "out_of_order"
SEQUENCE_JUMP = "sequence_jump"
TIME_JUMP = "time_jump"
TIME_BACK = "time_back"
STALE_SESSION = "stale_session"


class StreamGuard:
    def __init__(self, max_sequence_gap: int = 86_400, max_time_gap_s: float = 86_400.0,
                 retired_sessions: int = 64):
        self.max_sequence_gap = max_sequence_gap
        self.max_time_gap_s = max_time_gap_s
        self.session: str | None = None
        self.sequence = -1
        self.t_s = 0.0
        self.time_base = None
        self.sessions_started = 0
        self._retired: OrderedDict = OrderedDict()
        self._retired_max = retired_sessions

    def check(self, session: str, sequence: int, t_s: float, time_base=None) -> str | None:
        """None if the message is taken (and becomes the newest), else the refusal reason."""
        if session == self.session:
            if sequence == self.sequence:
                return DUPLICATE
            if sequence < self.sequence:
                return OUT_OF_ORDER
            if sequence - self.sequence > self.max_sequence_gap:
                return SEQUENCE_JUMP
            if t_s - self.t_s > self.max_time_gap_s:
                return TIME_JUMP
            if t_s < self.t_s and time_base == self.time_base:
                return TIME_BACK
        elif session in self._retired:
            return STALE_SESSION
        elif self.session is not None:
            if t_s - self.t_s > self.max_time_gap_s:
                return TIME_JUMP
            self._retired[self.session] = None
            while len(self._retired) > self._retired_max:
                self._retired.popitem(last=False)
        if session != self.session:
            self.session = session
            self.sessions_started += 1
        self.sequence = sequence
        self.t_s = t_s
        self.time_base = time_base
        return None

    def is_newest(self, session: str, sequence: int) -> bool:
        """Is this the message taken last (a repeat of it is a lock-step resend)?"""
        return session == self.session and sequence == self.sequence
