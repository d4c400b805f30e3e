"""The worker loop the processes share: take items off a queue until told to stop, handle
each, and survive any one item's failure (counted by the caller's `on_error`)."""

from __future__ import annotations

import queue
import threading
from typing import Callable


def serve(items: queue.Queue, stop: threading.Event, handle: Callable,
          on_error: Callable[[Exception], None]):
    while not stop.is_set():
        try:
            item = items.get(timeout=0.2)
        except queue.Empty:
            continue
        try:
            handle(*item)
        except Exception as exc:  # a service never dies of one message
            on_error(exc)
        finally:
            items.task_done()
