"""The adapter's flight log: telemetry, decisions and events as JSON messages in one MCAP file
(readable with Foxglove or ``mcap``'s reader), written to a temporary name and renamed only
when closed, so an interrupted flight never leaves a half-written log under the real name."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

from mcap.writer import Writer

TOPICS = {
    "/telemetry": "Each vehicle's state as the adapter read it at a decision (mission NED)",
    "/decision": "The policy's observation summary and action for every vehicle, per step",
    "/event": "Phases, commands and their ACKs, STATUSTEXT from the vehicles",
}


class FlightLog:
    def __init__(self, path: Path) -> None:
        self.path = path
        self._tmp = path.with_name(path.name + ".partial")
        path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self._tmp, "wb")
        self._writer = Writer(self._file)
        self._writer.start(profile="", library="defoneos-mava fly")
        self._channels: dict[str, int] = {}
        for topic, title in TOPICS.items():
            schema = self._writer.register_schema(name=topic.strip("/"), encoding="jsonschema", data=json.dumps({"type": "object", "title": title}).encode())
            self._channels[topic] = self._writer.register_channel(topic=topic, message_encoding="json", schema_id=schema)
        self.messages = 0

    def write(self, topic: str, body: dict[str, Any], vehicle_time_s: float | None = None) -> None:
        now = time.time_ns()
        publish = int(vehicle_time_s * 1e9) if vehicle_time_s is not None else now
        self._writer.add_message(channel_id=self._channels[topic], log_time=now, publish_time=publish, data=json.dumps(body, default=_plain).encode())
        self.messages += 1

    def close(self, keep: bool = True) -> None:
        self._writer.finish()
        self._file.close()
        if keep:
            self._tmp.replace(self.path)
        else:
            self._tmp.unlink(missing_ok=True)


def _plain(x: Any) -> Any:
    if hasattr(x, "tolist"):
        return x.tolist()
    raise TypeError(type(x).__name__)


def read_log(path: Path) -> list[tuple[str, dict]]:
    """(topic, body) of every message, in file order: for tests and quick looks."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        return [(channel.topic, json.loads(message.data)) for _, channel, message in make_reader(f).iter_messages()]
