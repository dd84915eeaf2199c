"""A bounded read-ahead thread: decode runs frame decoding ahead of the resize, the streamed
cache reads shards ahead of training. The worker's exception is raised in the consumer."""

from __future__ import annotations

import queue
import threading


class Prefetch:
    """Iterate `iterator` on a worker thread, at most `depth` items ahead of the consumer
    (`depth` 0: unbounded). Use as a context manager; leaving it stops and joins the worker."""

    _END = object()

    def __init__(self, iterator, depth: int, name: str = "affordtissue-prefetch"):
        self._it, self._q, self._stop = iterator, queue.Queue(maxsize=depth), threading.Event()
        self._thread = threading.Thread(target=self._work, name=name, daemon=True)

    def _work(self):
        try:
            for item in self._it:
                if not self._put(item):
                    return
            self._put(self._END)
        except BaseException as e:  # re-raised in the consumer
            self._put(e)

    def _put(self, item) -> bool:
        """Put, waiting for room; False once the consumer has left."""
        while not self._stop.is_set():
            try:
                self._q.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def __enter__(self):
        self._thread.start()
        return self

    def __iter__(self):
        while True:
            item = self._q.get()
            if item is self._END:
                return
            if isinstance(item, BaseException):
                raise item
            yield item

    def __exit__(self, *exc):
        self._stop.set()
        while self._thread.is_alive():  # unblock a worker waiting on a full queue, then join
            try:
                self._q.get_nowait()
            except queue.Empty:
                pass
            self._thread.join(timeout=0.05)
