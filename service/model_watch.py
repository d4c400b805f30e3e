"""Hot swap for a running diagnosis: watch what a resolver names as the model to serve (the
registry's `production` alias) and, when it changes, load and warm the new bundle off the
sample path, then swap it in between two samples (DiagnosisPipeline.swap, under the service's
lock). The resolver is asked every `interval_s` and whenever `poke` is called; with the
registry's resolver (`registry_resolver`) a check is one indexed query, so asking every 50 ms
costs nothing and an alias move is served within that.

A bundle that fails to load, or that the pipeline refuses, is logged and counted, and the
model served keeps running; the watcher tries again only when the resolver names another
version. Each swap is recorded (`swaps`: from, to, the satellites whose features carried over
or started afresh, and the milliseconds from noticing the move to serving the new model), and
every swap, refusal and stop is passed to `on_record` (diagnose stores them: the store's
`model_swaps`, `GET /models/{name}/swaps`).
The same watcher, given `swap` and `clear`, follows the `shadow` alias for the shadow lane
(service/shadow.py), which stops when that alias is cleared.
"""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path
from typing import Callable

import numpy as np

from fdir.models.bundle import BundleError
from fdir.models.served import ServedBundle

log = logging.getLogger("fdir.diagnose")


def warm(factory) -> None:
    """Run the bundle's models once on a zero row, so that the first sample after the swap
    does not pay for onnxruntime's first-run set-up."""
    served = factory()
    width = len(served.bundle.features.names)
    served.bundle.detector.score(np.zeros((1, width)))
    served.bundle.isolator.predict(np.zeros((1, width)))


def registry_resolver(registry, name: str, alias: str = "production"):
    """A resolver of `registry`'s alias of `name`: ("name@version", bundle folder), asking
    the index again only when the alias's move id has grown (one indexed query a check). The
    folder is checked against the index when the alias moves; a folder that fails the check
    comes back as ("name@version", the error), which the watcher refuses."""
    cached = {"move": None, "target": None}

    def resolve():
        move = registry.alias_move_id(name, alias)
        if move != cached["move"]:
            cached["move"] = move
            version = registry.alias_version(name, alias)
            if version is None:
                cached["target"] = None
            else:
                try:
                    cached["target"] = (f"{name}@{version}", registry.path(name, version))
                except (BundleError, ValueError, OSError) as exc:
                    cached["target"] = (f"{name}@{version}", exc)
        return cached["target"]

    return resolve


class ModelWatcher:
    def __init__(self, service, resolve: Callable[[], tuple[str, Path | Exception] | None],
                 served: str | None = None, interval_s: float = 2.0,
                 swap: Callable[[Callable, str], dict] | None = None,
                 clear: Callable[[], str | None] | None = None, role: str = "model",
                 on_record: Callable[[dict], None] | None = None):
        """`swap(factory, label)` serves the new model (default: the service pipeline's
        hot swap) and `clear()`, if given, stops serving when the resolver names nothing (the
        shadow alias cleared); both are called under the service's lock. `role` names what
        is served in the log."""
        self.service = service
        self.resolve = resolve
        self.served = served  # the label (name@version) of the model served now
        self.interval_s = interval_s
        self._swap = swap or (lambda factory, label: service.pipeline.swap(factory))
        self._clear = clear
        self.role = role
        self._on_record = on_record or (lambda record: None)
        self.swaps: list[dict] = []
        self.failures: list[dict] = []
        self._refused: tuple[str, str] | None = None  # (label, why), set at once
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="model-watch", daemon=True)

    def start(self) -> "ModelWatcher":
        self._thread.start()
        return self

    def poke(self, *_):
        """Look now (an alias moved)."""
        self._wake.set()

    def problem(self) -> str | None:
        """What `/health` should say while the alias names a model this process refused."""
        refused = self._refused
        if refused is None:
            return None
        return (f"{self.role} {refused[0]} refused ({refused[1]}); "
                f"{self.served or 'nothing'} served instead")

    def check(self) -> dict | None:
        """Ask the resolver once; swap if it names another model. Returns the swap's record."""
        noticed = time.perf_counter()
        target = self.resolve()
        if target is None:
            self._refused = None  # the alias names nothing: nothing is refused either
            if self._clear is not None and self.served is not None:
                with self.service.lock:
                    self._clear()
                log.warning("%s %s no longer served: its alias points nowhere", self.role,
                            self.served)
                self._on_record({"role": self.role, "outcome": "cleared", "from": self.served,
                                 "reason": "the alias points nowhere"})
                self.served = None
            return None
        label, path = target
        if label == self.served:
            self._refused = None  # the alias is back on what is served: nothing refused now
            return None
        if self._refused is not None and label == self._refused[0]:
            return None
        try:
            if isinstance(path, Exception):
                raise path
            factory = ServedBundle.factory(path, label)
            warm(factory)
            with self.service.lock:
                report = self._swap(factory, label)
        except (BundleError, ValueError, OSError) as exc:
            reason = " ".join(str(exc).split())
            self._refused = (label, reason)
            self.failures.append({"label": label, "reason": reason})
            self._on_record({"role": self.role, "outcome": "refused", "from": self.served,
                             "to": label, "reason": reason})
            log.error("%s %s not served (%s); %s keeps running", self.role, label, reason,
                      self.served)
            return None
        done = time.perf_counter()
        report.update({"label": label, "swap_ms": (done - noticed) * 1e3, "done_s": done})
        self.swaps.append(report)
        self._on_record({"role": self.role, "outcome": "swapped", **report})
        self.served, self._refused = label, None
        if report["from"] is None:  # the first served, not a change of model
            log.info("%s serving %s (loaded in %.1f ms)", self.role, report["to"],
                     report["swap_ms"])
        else:
            log.warning("%s swapped: %s -> %s in %.1f ms (features carried for %d "
                        "satellite(s), started afresh for %d)", self.role, report["from"],
                        report["to"], report["swap_ms"], len(report["carried"]),
                        len(report["rebuilt"]))
        return report

    def _run(self):
        while not self._stop.is_set():
            try:
                self.check()
            except Exception:  # the sample path must outlive a broken resolver
                log.exception("model watch: the check failed; the model served keeps running")
            self._wake.wait(self.interval_s)
            self._wake.clear()

    def close(self):
        self._stop.set()
        self._wake.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5.0)
