"""When the extractor extracts, and the order in which the tracker takes the images: the
rules the extractor and tracker nodes and the in-process run (``topofold.system``) share, so the
node graph and the in-process run take the same decision on every frame.

- :class:`ExtractionSchedule`: whether an extraction is due on an image (``extract_when``
  ``always`` or ``between_folds``: only until the first success and while the controller's
  last status says ``extract``; at most one success per ``period_s`` of ROS time; a failure is
  retried on the next image).
- :class:`InExtractorOrder`: the tracker's queue when it takes the images in the extractor's
  order: an image is taken once the extractor's verdict on it is in (and, for an extracted
  image, its graph), or once it has waited ``wait_s``; an extracted image seeds the tracker,
  any other is tracked.

No ROS here: the nodes feed these what arrives and act on what they return.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Any

EXTRACT_WHEN = ("always", "between_folds")


class ExtractionSchedule:
    """Whether an extraction is due on an image, from the extractions so far and the
    controller's last status."""

    def __init__(self, extract_when: str = "always", period_s: float = 0.0) -> None:
        if extract_when not in EXTRACT_WHEN:
            raise ValueError(f"extract_when={extract_when!r}: use one of {EXTRACT_WHEN}")
        self.extract_when = extract_when
        self.period_ns = int(period_s * 1e9)
        self.stage = "extract"  # the controller's last stage (FoldStatus.stage)
        self.extracted = False  # a graph was extracted
        self.last_extract_ns: int | None = None

    @property
    def stage_matters(self) -> bool:
        """Whether the next decision depends on the controller's stage."""
        return self.extract_when == "between_folds" and self.extracted

    def skip_reason(self, stamp_ns: int) -> str:
        """Why no extraction is due on the image of ``stamp_ns``; "" when one is."""
        if self.stage_matters and self.stage != "extract":
            return f"between_folds: the controller's stage is {self.stage!r}"
        last = self.last_extract_ns
        if last is not None and 0 <= stamp_ns - last < self.period_ns:
            return f"within {self.period_ns * 1e-9:g} s of the last extraction"
        return ""

    def on_status(self, stage: str) -> None:
        self.stage = stage

    def on_extracted(self, stamp_ns: int) -> None:
        """A graph was extracted from the image of ``stamp_ns``."""
        self.extracted = True
        self.last_extract_ns = stamp_ns


@dataclass(frozen=True)
class Take:
    """One image taken: ``seed`` (the tracker is seeded with ``graph`` at ``image``; no
    tracks) or ``track`` (``image`` is tracked; ``graph``, when set, is a graph of an image
    that never arrived, to seed the tracker with first); ``timed_out``: the verdict did not
    come in time."""

    kind: str
    stamp_ns: int
    image: Any
    graph: Any = None
    timed_out: bool = False


class InExtractorOrder:
    """The tracker's images in the extractor's order. ``push_image``, ``on_verdict`` and
    ``on_graph`` record what arrives (verdicts: ``ExtractionStatus``; graphs: ``TopoGraph``);
    ``take(now)`` returns the images that can be taken now, in order."""

    def __init__(self, wait_s: float = 5.0, keep: int = 60) -> None:
        self.wait_s = float(wait_s)
        self.keep = max(8, int(keep))
        self._queue: deque[tuple[int, Any, float]] = deque()
        self._verdicts: dict[int, Any] = {}
        self._graphs: dict[int, Any] = {}
        self._seeded_ns = -1  # the stamp of the graph last seeded

    def push_image(self, stamp_ns: int, image: Any, now: float) -> None:
        self._queue.append((stamp_ns, image, now))

    def on_verdict(self, verdict) -> None:
        self._verdicts[verdict.stamp_ns] = verdict
        self._trim(self._verdicts)

    def on_graph(self, graph) -> None:
        self._graphs[graph.stamp_ns] = graph
        self._trim(self._graphs)

    @property
    def waiting(self) -> int:
        return len(self._queue)

    def _trim(self, by_stamp: dict) -> None:
        while len(by_stamp) > self.keep:
            del by_stamp[min(by_stamp)]

    def take(self, now: float) -> list[Take]:
        out: list[Take] = []
        while self._queue:
            stamp, image, since = self._queue[0]
            verdict = self._verdicts.get(stamp)
            graph = self._graphs.get(stamp)
            ready = verdict is not None and (verdict.outcome != "extracted" or graph is not None)
            if not ready and now - since < self.wait_s:
                break
            self._queue.popleft()
            if ready and verdict.outcome == "extracted":
                self._seeded_ns = stamp
                out.append(Take("seed", stamp, image, graph))
                continue
            # a graph of an image that never arrived here (this node came up late)
            missed = [s for s in self._graphs if self._seeded_ns < s < stamp]
            first = self._graphs[max(missed)] if missed else None
            if first is not None:
                self._seeded_ns = first.stamp_ns
            out.append(Take("track", stamp, image, first, timed_out=not ready))
        return out
