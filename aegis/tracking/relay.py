"""A job attempt's MLflow run, fed from its worker's events file (`aegis.jobs.events`): params,
metrics and the dataset as they come, artifacts once the job has ended (when its files are
final), then its log. The parent process is the store's only writer; workers never open it."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from aegis.jobs.events import replay
from aegis.tracking.tracker import MlflowTracker


class RunRelay:
    def __init__(self, tracker: MlflowTracker):
        self.tracker = tracker
        self._artifacts: list[tuple[str, str | None]] = []

    def feed(self, event: dict[str, Any]) -> None:
        artifact = replay(event, self.tracker)
        if artifact:
            self._artifacts.append(artifact)
        self.tracker.flush_if_due()

    def tick(self) -> None:
        """Send metrics a quiet worker left buffered (the tracker flushes by calls or time)."""
        self.tracker.flush_if_due()

    def close(self, log_path: Path | None = None) -> None:
        self.tracker.flush()
        for path, artifact_path in self._artifacts:
            if Path(path).is_file():
                self.tracker.log_artifact(path, artifact_path)
        if log_path is not None and log_path.is_file():
            self.tracker.log_artifact(str(log_path))
