"""Writing a run's recording (MCAP): protocol messages, scene, metrics; crash-safe chunks
(isapf/record.py has the format)."""

from __future__ import annotations

import json
import logging
import threading
import time
from array import array
from collections import Counter
from pathlib import Path
from typing import Any

from mcap.data_stream import RecordBuilder
from mcap.records import ChunkIndex
from mcap.writer import CompressionType, Writer

from isapf import __version__
from isapf.record_consts import MAX_STEPS, META_NAME, SCENE_TOPIC
from isapf.record_reader import part_name
from isapf.record_schemas import (
    _jsonable,
    _schema_parts,
    dumps,
    known_types,
    message_schema,
)
from isapf.scene import Scene, scene_update_schema

log = logging.getLogger("isapf.record")

# -- the writer -----------------------------------------------------------------------------


class _FlushingFile:
    """A file that `mcap.writer.Writer` writes to; chunk writes reach the OS immediately."""

    def __init__(self, path: Path) -> None:
        self._f = open(path, "wb")  # noqa: SIM115 - closed by RecordWriter.close
        self._pos = 0

    def write(self, data: bytes) -> int:
        n = self._f.write(data)
        self._pos += n
        return n

    def tell(self) -> int:
        """The bytes written so far, counted: the file's own tell() is an lseek system call
        per message (it released the GIL, and the recorder thread then waited to get it back)."""
        return self._pos

    def flush(self) -> None:
        self._f.flush()

    def close(self) -> None:
        self._f.close()


#: Keep each finished chunk's index record serialized (`_PackedChunkIndex`).
PACK_CHUNK_INDEXES = True


class _PackedChunkIndex:
    """A chunk's index record, serialized: what the mcap writer keeps of each chunk until the
    file closes. As a ChunkIndex with a dict of channel offsets it was ~3.6 KB at field-16
    (1.7 chunks a second: the recorder's memory grew 0.4 MB a minute), as bytes ~0.6 KB; the
    file's summary holds the same bytes."""

    __slots__ = ("data",)

    def __init__(self, index: ChunkIndex) -> None:
        b = RecordBuilder()
        index.write(b)
        self.data = b.end()

    def write(self, stream: RecordBuilder) -> None:
        stream.write(self.data)


def _compression(name: str) -> CompressionType:
    if name == "auto":
        try:
            import lz4.frame  # noqa: F401
        except ImportError:
            return CompressionType.NONE
        return CompressionType.LZ4
    table = {"none": CompressionType.NONE, "lz4": CompressionType.LZ4, "zstd": CompressionType.ZSTD}
    if name not in table:
        raise ValueError(f"compression={name!r}: expected auto, none, lz4 or zstd")
    return table[name]


#: Entities in one scene message at most (one update larger than this is written whole, alone).
#: 128: a 100-agent step's links (100 obs), estimates (100 reports) or true positions (one
#: truth) fit in one message each, while at 1,000 agents the pending batch, what a kill loses
#: of it, and the message Foxglove decodes at once stay ~200 KB of JSON (~1.6 KB per link
#: entity); at ~100 entities a message's fixed cost (~5 us) is already under 1 % of what its
#: entities cost to build and encode (~20 us each).
SCENE_BATCH_MAX = 128


class _SceneBatch:
    """Consecutive SceneUpdates derived from one kind of message, pending as one update.

    The recording writes them as one `foxglove.SceneUpdate`: per message, the writer's and the
    mcap library's overhead was most of the scene's cost (a 100-agent step made ~200 scene
    messages). `add` keeps what Foxglove shows exact: an entity id at most once per batch
    (replace-by-id), an update with deletions only as a batch's first (Foxglove applies a
    message's deletions before its entities). The batch holds each update's entities and
    deletions as JSON already (`dumps`), not the dicts: dicts kept alive would be traversed
    by every garbage collection meanwhile (3x the collections: more than the messages saved).
    """

    def __init__(self) -> None:
        self.kind = ""
        self.deletions: list[bytes] = []  # the insides of JSON arrays, one per update
        self.entities: list[bytes] = []
        self.ids: set[Any] = set()  # the entities' ids; empty: nothing pending
        self.ns = 0  # the log time of the last update merged
        self.since = 0.0  # time.monotonic() when the first one was

    def add(self, kind: str, upd: dict[str, Any], ns: int) -> bool:
        """Merge `upd` (with entities, of a `kind` message) into the batch; False (nothing
        merged) if the batch must be written first."""
        ents, dels = upd["entities"], upd["deletions"]
        ids = [e["id"] for e in ents]
        pending = self.ids
        if not pending:
            self.kind, self.since = kind, time.monotonic()
        elif (
            kind != self.kind
            or len(pending) + len(ids) > SCENE_BATCH_MAX
            or dels
            or not pending.isdisjoint(ids)
        ):
            return False
        if dels:
            self.deletions.append(dumps(dels)[1:-1])
        self.entities.append(dumps(ents)[1:-1])
        pending.update(ids)
        self.ns = ns
        return True

    def take(self) -> tuple[bytes, int]:
        """The merged SceneUpdate's JSON (what `dumps` makes of it) and its log time; the batch
        is empty again."""
        data = b'{"deletions":[%s],"entities":[%s]}' % (
            b",".join(self.deletions),
            b",".join(self.entities),
        )
        self.deletions, self.entities, self.ids = [], [], set()
        return data, self.ns


class RecordWriter:
    """An MCAP recording of one run: thread-safe, a context manager, readable after a kill."""

    def __init__(
        self,
        path: str | Path,
        *,
        meta: dict[str, Any],
        swarm: str | None = None,
        compression: str = "auto",
        chunk_size: int = 64 * 1024,
        flush_interval_s: float = 1.0,
        scene: bool = True,
        path_every: int = 25,
        max_path_points: int = 250,
        split_every: int | None = None,
        split_bytes: int | None = None,
    ) -> None:
        """Open `path` (truncating it) and write the header, metadata and scenario.json.

        `split_every` N: the recording is consecutive files (`path`, then
        recording-00001.mcap, ...: `isapf.record_reader.part_name`), a new one at each truth
        of a step that is a multiple of N; each is complete on its own (metadata, scenario,
        schemas, the scene's statics and paths again), and the reader reads the set as one.
        It bounds each file and what the mcap writer keeps for a file's index (~50 bytes a
        chunk and channel, a chunk a second: 0.2 MB a minute at field-16, 1-2 at field-100).
        `split_bytes`: likewise at the first truth once the file has this many bytes."""
        self.path = Path(path)
        self.paths = [self.path]  # every file written so far (a split recording's parts)
        self.meta = dict(meta)
        self.swarm = swarm or self.meta.get("swarm")
        self._lock = threading.Lock()
        self._closed = False
        self._comp = _compression(compression)  # fail before creating the file
        self._chunk_size = int(chunk_size)
        if split_every is not None and split_every < 1:
            raise ValueError(f"split_every={split_every}: expected a whole number >= 1")
        self.split_every = split_every
        if split_bytes is not None and split_bytes < 1:
            raise ValueError(f"split_bytes={split_bytes}: expected a whole number >= 1")
        self.split_bytes = split_bytes
        self._part_step = 0  # the step the current part starts at
        self._flush_interval = float(flush_interval_s)
        self.counts: Counter[str] = Counter()
        #: step -> log time of its truth message (-1: none): 8 bytes a step, not a dict's ~100
        self._truth_ns = array("q")
        self._last_ns = 0
        scen = self.meta.get("scenario")
        self._scene = (
            Scene(scen if isinstance(scen, dict) else None, path_every, max_path_points)
            if scene
            else None
        )
        self._batch = _SceneBatch()
        self._open(self.path)

    def _open(self, path: Path) -> None:
        """Start a file: header, metadata, scenario.json; channels and schemas anew."""
        self._file = _FlushingFile(path)
        self._writer = Writer(
            self._file,  # type: ignore[arg-type]
            chunk_size=self._chunk_size,
            compression=self._comp,
        )
        self._last_flush = time.monotonic()
        self._packed = 0  # the chunk indexes packed so far (`_pack`)
        self._schemas: dict[str, int] = {}
        self._channels: dict[tuple[str, str], int] = {}
        self._seq: Counter[int] = Counter()
        scen = self.meta.get("scenario")
        w = self._writer
        w.start(profile="", library=f"isapf/{__version__}")
        w.add_metadata(META_NAME, {str(k): dumps(v).decode() for k, v in self.meta.items()})
        body = scen if isinstance(scen, dict) else self.meta
        w.add_attachment(
            create_time=time.time_ns(),
            log_time=0,
            name="scenario.json",
            media_type="application/json",
            data=json.dumps(_jsonable(body), indent=2).encode(),
        )
        self._file.flush()

    # -- context manager ----------------------------------------------------------------
    def __enter__(self) -> RecordWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def closed(self) -> bool:
        return self._closed

    # -- channels -----------------------------------------------------------------------
    def _schema_id(self, kind: str) -> int:
        if kind not in self._schemas:
            if kind == "scene":
                name, body = "foxglove.SceneUpdate", scene_update_schema()
            elif kind in known_types():
                name, body = _schema_parts(kind)[0], message_schema(kind)
            else:
                self._schemas[kind] = 0  # unknown type: schemaless JSON
                return 0
            self._schemas[kind] = self._writer.register_schema(
                name=name, encoding="jsonschema", data=json.dumps(body).encode()
            )
        return self._schemas[kind]

    def _channel(self, topic: str, kind: str) -> int:
        key = (topic, kind)
        if key not in self._channels:
            self._channels[key] = self._writer.register_channel(
                topic=topic, message_encoding="json", schema_id=self._schema_id(kind)
            )
        return self._channels[key]

    def _add(self, topic: str, kind: str, data: bytes, ns: int) -> None:
        cid = self._channel(topic, kind)
        before = self._file.tell()
        self._writer.add_message(
            channel_id=cid, log_time=ns, data=data, publish_time=ns, sequence=self._seq[cid]
        )
        self._seq[cid] += 1
        self.counts[topic] += 1
        now = time.monotonic()
        if self._file.tell() != before:  # a chunk was finished: hand it to the OS now
            self._file.flush()
            self._last_flush = now
            self._pack()
        elif now - self._last_flush >= self._flush_interval:
            self._writer.flush()
            self._file.flush()
            self._last_flush = now
            self._pack()

    def _pack(self) -> None:
        """Serialize the chunk indexes the mcap writer added since the last call (it writes
        each one's `write` into the summary at `finish`; a library without that list is
        left alone)."""
        idx = getattr(self._writer, "_Writer__chunk_indices", None)
        if not PACK_CHUNK_INDEXES or not isinstance(idx, list):
            return
        for i in range(self._packed, len(idx)):
            if isinstance(idx[i], ChunkIndex):
                idx[i] = _PackedChunkIndex(idx[i])
        self._packed = len(idx)

    def _add_scene(self, kind: str, upd: dict[str, Any], ns: int) -> None:
        """Merge a SceneUpdate into the pending batch, writing the batch first if it cannot
        take it, and after if it is full."""
        b = self._batch
        if not b.add(kind, upd, ns):
            self._write_scene()
            b.add(kind, upd, ns)
        if len(b.ids) >= SCENE_BATCH_MAX:
            self._write_scene()

    def _write_scene(self) -> None:
        """Write the pending scene batch (if any) as one message."""
        if self._batch.ids:
            data, ns = self._batch.take()
            self._add(SCENE_TOPIC, "scene", data, ns)

    # -- public API ---------------------------------------------------------------------
    def write(self, topic: str, msg: dict[str, Any], log_time_ns: int) -> None:
        """Record one protocol message (a decoded dict with "type"); derive the scene from it.

        The scene is written in batches (`_SceneBatch`): a batch is written when a message of
        another kind makes scene, when it is full, at `flush`/`close`, and once it is older
        than `flush_interval_s` (looked at with each message, like the chunk's flushing), so
        that a kill loses at most that one pending batch more than the chunk in progress."""
        kind = str(msg.get("type", ""))
        ns = max(int(log_time_ns), 0)
        data = dumps(msg)
        with self._lock:
            if self._closed:
                log.debug("write to a closed recording dropped (%s)", topic)
                return
            if self.swarm is None and topic.startswith("isapf/"):
                self.swarm = topic.split("/")[1]
            step = msg.get("step") if kind == "truth" else None
            if isinstance(step, int) and not isinstance(step, bool) and 0 <= step <= MAX_STEPS:
                self._maybe_split(step)
                self._note_truth(step, ns)
            self._add(topic, kind, data, ns)
            self._last_ns = max(self._last_ns, ns)
            if self._scene is not None and kind in ("truth", "report", "obs"):
                upd = self._scene.update(kind, msg, ns)
                if upd is not None and upd["entities"]:
                    self._add_scene(kind, upd, ns)
            if self._batch.ids and time.monotonic() - self._batch.since >= self._flush_interval:
                self._write_scene()

    def _note_truth(self, step: int, ns: int) -> None:
        t = self._truth_ns
        if step >= len(t) + 65536:
            return  # (not a run's next step: a forged one must not allocate)
        if step >= len(t):
            t.extend([-1] * (step + 1 - len(t)))
        t[step] = ns

    def _maybe_split(self, step: int) -> None:
        """At a truth of step k x split_every, or once the file has split_bytes: finish this
        file and start the next one."""
        n, size = self.split_every, self.split_bytes
        if step <= self._part_step:
            return
        by_steps = n is not None and step % n == 0
        if not by_steps and (size is None or self._file.tell() < size):
            return
        self._write_scene()
        self._writer.finish()
        self._file.flush()
        self._file.close()
        self._part_step = step
        path = self.path.parent / part_name(len(self.paths))
        self.paths.append(path)
        self._open(path)
        if self._scene is not None:
            self._scene.last_refresh = None  # the next truth draws statics and paths again

    def metrics_topic(self) -> str:
        """isapf/<swarm>/world/metrics (swarm from the constructor, meta or the topics seen)."""
        return f"isapf/{self.swarm or 'default'}/world/metrics"

    def write_metrics(
        self, step: int, crb: float, rmse: float | None, log_time_ns: int | None = None
    ) -> None:
        """Record the numbers a Plot panel wants for step t: CRB bound and RMSE, in m.

        Without `log_time_ns`, the metrics take the log time of step t's truth message, so that
        metrics computed after the run still line up with the mission on Foxglove's timeline.
        """
        msg = {"type": "metrics", "step": int(step), "crb": crb, "rmse": rmse}
        data = dumps(msg)
        with self._lock:
            if self._closed:
                return
            if log_time_ns is None:
                t = self._truth_ns
                k = int(step)
                log_time_ns = t[k] if 0 <= k < len(t) and t[k] >= 0 else self._last_ns
            self._add(self.metrics_topic(), "metrics", data, max(int(log_time_ns), 0))

    def flush(self) -> None:
        """Write the pending scene batch, finish the chunk in progress and hand everything to
        the OS."""
        with self._lock:
            if not self._closed:
                self._write_scene()
                self._writer.flush()
                self._file.flush()
                self._last_flush = time.monotonic()

    def close(self) -> None:
        """Write the summary and footer (indexed file) and close; safe to call twice."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._write_scene()
                self._writer.finish()
                self._file.flush()
            finally:
                self._file.close()
