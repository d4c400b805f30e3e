"""The diagnosis's exclusion commands sent off the thread that reads the samples, in order per
satellite (service/diagnose.py).

A job is what one decided sample leaves to do for its satellite: its commands, each a query
to the estimator waited on until its reply or its timeout and then processed (`send`), and
then its `diagnosed` watermark (`finish`). A satellite's jobs run one after the other, in
the order submitted, on one of `threads` worker threads at a time; different satellites' jobs
run at once. So a command left unanswered holds back only its own satellite: its later
samples are still decided as they arrive, their watermarks queued behind the command, while
every other satellite's are published. A job without commands for a satellite with nothing
queued is finished at once on the submitting thread (the common case: no queue, no thread
switch).

With `threads=0` every job runs in line, on the submitting thread, before `submit` returns:
the synchronous behaviour that in-memory runs rely on.

`close` lets the workers finish what is queued for at most `drain_s`, then drops what is
left (logged: those commands are not sent, those watermarks not published) and joins the
workers; a job submitted afterwards runs in line. Jobs are submitted from one thread at a
time (the bus's dispatcher)."""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from typing import Callable

log = logging.getLogger("fdir.diagnose")


class CommandSender:
    def __init__(self, send: Callable[[dict], None], threads: int = 0,
                 send_timeout_s: float = 1.0, drain_s: float = 2.0):
        if threads < 0:
            raise ValueError("threads must be >= 0")
        self.send = send
        self.send_timeout_s = send_timeout_s
        self.drain_s = drain_s
        self.dropped_jobs = 0
        self._cond = threading.Condition()
        # a satellite is here while it has jobs queued or one running; `_ready` holds those
        # with jobs queued and none running, so that one worker at a time runs a satellite's
        self._queues: dict[str, deque] = {}
        self._ready: deque = deque()
        self._closing = False
        self._deadline = float("inf")
        self._workers = [threading.Thread(target=self._work, name=f"commands-{i}", daemon=True)
                         for i in range(threads)]
        for worker in self._workers:
            worker.start()

    @property
    def threads(self) -> int:
        return len(self._workers)

    def submit(self, satellite: str, commands: list[dict], finish: Callable[[], None]):
        """Send `commands` in order, then call `finish`, after every job submitted before for
        `satellite`."""
        job = (commands, finish)
        with self._cond:
            queue = self._queues.get(satellite)
            queued = queue is not None or (commands and self._workers and not self._closing)
            if queued:
                if queue is None:
                    queue = self._queues[satellite] = deque()
                    self._ready.append(satellite)
                    self._cond.notify()
                queue.append(job)
        if not queued:
            self._run(job)

    def _run(self, job):
        commands, finish = job
        for command in commands:
            try:
                self.send(command)
            except Exception:  # one command's failure must not hold its satellite back
                log.exception("sending command %s failed", command.get("command_id"))
        try:
            finish()
        except Exception:
            log.exception("finishing a sample after its commands failed")

    def _work(self):
        while True:
            with self._cond:
                while not self._ready and not self._closing:
                    self._cond.wait()
                if not self._ready:
                    return
                satellite = self._ready.popleft()
                queue = self._queues[satellite]
                if time.monotonic() > self._deadline:
                    self.dropped_jobs += len(queue)
                    del self._queues[satellite]
                    continue
                job = queue.popleft()
            self._run(job)
            with self._cond:
                if queue:
                    self._ready.append(satellite)
                    self._cond.notify()
                else:
                    del self._queues[satellite]

    def close(self):
        """Finish what is queued within `drain_s`, drop the rest, and join the workers."""
        if not self._workers:
            return
        with self._cond:
            self._closing = True
            self._deadline = time.monotonic() + self.drain_s
            self._cond.notify_all()
        # a worker past the deadline is at most in one query, which ends by its timeout
        join_until = self._deadline + self.send_timeout_s + 1.0
        for worker in self._workers:
            worker.join(max(0.0, join_until - time.monotonic()))
        alive = [w.name for w in self._workers if w.is_alive()]
        if alive:
            log.warning("command sender threads %s still running after %.1f s", alive,
                        self.drain_s + self.send_timeout_s + 1.0)
        if self.dropped_jobs:
            log.warning("closing: %d queued sample(s) dropped, their commands not sent and "
                        "their watermarks not published", self.dropped_jobs)
        self._workers = []
