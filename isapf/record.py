"""Run recordings as MCAP files: protocol messages, Foxglove scenes and metrics (README "Records").

This module is the recordings' face: the writer is `isapf.record_writer`, the reader
`isapf.record_reader`, the message schemas and encoding `isapf.record_schemas`, the
Foxglove scene `isapf.scene`; their names are re-exported here.

A recording holds every protocol message it is given (JSON message encoding, one JSON Schema
per message type, topics = the Zenoh key expressions), the run's metadata (an MCAP metadata
record named "isapf" whose values are JSON strings, and an attachment `scenario.json`), a
Foxglove 3-D scene on topic `scene` (`foxglove.SceneUpdate`, derived from truth and report
messages) and a numeric topic `isapf/<swarm>/world/metrics` for Foxglove's Plot panel.

Scene: true positions (labelled spheres) with every truth message, estimates (a sphere and a
translucent disc of radius sqrt(var)) with every report, radio links (line lists from the
agent to each transmitter it heard) with every obs message; anchors (cubes), lettered waypoints,
obstacles (cylinders) and each agent's true path (a line strip decimated to at most
`max_path_points` points, so the file stays O(steps)) are re-sent every `path_every` truth
steps, so that after a seek in Foxglove they are back within that many steps. The recording
writes the updates of consecutive messages of one kind (a step's obs, its truth, its reports)
as one SceneUpdate of at most 128 entities, each id once, at the last one's log time (a
100-agent step: 3 scene messages in step order, ~12 as a real swarm's obs and reports
interleave, not 201); `isapf view` sends one per message. Plot panel:
`"isapf/<swarm>/world/metrics".crb` and `.rmse`, or `"isapf/<swarm>/world/truth".crb`.

Crash safety: messages go into small chunks (`chunk_size`, 64 KiB uncompressed by default;
the run's recorder, isapf.recorder, uses 1 MiB), each finished chunk is flushed to the
operating system at once, and a chunk is finished at least every `flush_interval_s` (1 s),
so a process killed with SIGKILL leaves a file whose only loss is the chunk in progress (at
most that second) and the scene's pending batch. (The mcap writer keeps an index entry per
chunk and channel until the file is closed, ~2 KB a chunk at field-16: the recorder's 64 KiB
chunks made that ~20 a second, its memory growing by 1.5 MB a minute; 1 MiB chunks make it
about one a second. `split_every` and `split_bytes` bound it: each file's index is written
and dropped as the file closes.) A killed run's file has no summary or footer. Of the `mcap`
library's readers, `mcap.reader.make_reader` on a seekable file gives a `SeekingReader`,
which starts from the footer and summary and raises on such a file (`InvalidMagic`,
`RecordLengthLimitExceeded` or another `McapError`, depending on where the cut fell). The
`NonSeekingReader` (what `make_reader` returns for a pipe, or
`mcap.reader.NonSeekingReader(f)`, best with `iter_messages(log_time_order=False)`) and
`mcap.stream_reader.StreamReader` read from the start and yield every complete record before
raising `EndOfFile` (or `struct.error`) at the cut: they tolerate truncation if the caller
catches that. `read_run` and `iter_messages` use a `StreamReader` that yields whole chunks,
decode each under its CRC, and stop quietly at the first incomplete record, so a truncated
recording reads as far as it was written.

Size (measured): a 1,500-step, 2-agent collaborative run is 2.0 MB with truth, reports,
metrics and scene (1.1 MB of it protocol messages), 2.6 MB when the agents' obs messages are
recorded too (lz4). Without compression it would be ~7 MB.

Compression: `mcap` 1.x compresses chunks with zstd (`zstandard`) or lz4 (`lz4`), each only
if that package is importable, otherwise it raises `UnsupportedCompressionError`; only
"none" needs nothing. `compression="auto"` takes lz4 when importable (it is here), else none.
"""

from __future__ import annotations

from isapf.record_consts import DIALECT, MAX_STEPS, MCAP_NAME, META_NAME, SCENE_TOPIC
from isapf.record_reader import (
    RunRecord,
    find_mcap,
    find_mcaps,
    iter_messages,
    iter_records,
    part_name,
    read_attachment,
    read_run,
)
from isapf.record_schemas import (
    dumps,
    known_types,
    message_record,
    message_schema,
    schema_names,
)
from isapf.record_writer import RecordWriter
from isapf.scene import ENTITY_KEYS, PALETTE, Scene, scene_update_schema, waypoint_label

#: The scene builder's name of old (isapf.viewer, tests).
_Scene = Scene

__all__ = [
    "DIALECT",
    "ENTITY_KEYS",
    "MAX_STEPS",
    "MCAP_NAME",
    "META_NAME",
    "PALETTE",
    "SCENE_TOPIC",
    "RecordWriter",
    "RunRecord",
    "Scene",
    "dumps",
    "find_mcap",
    "find_mcaps",
    "iter_messages",
    "iter_records",
    "known_types",
    "message_record",
    "message_schema",
    "part_name",
    "read_attachment",
    "read_run",
    "scene_update_schema",
    "schema_names",
    "waypoint_label",
]
