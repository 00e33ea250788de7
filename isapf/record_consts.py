"""Names and limits of a run's recording (isapf/record.py has the format)."""

from __future__ import annotations

#: The file name of the recording inside a run directory.
MCAP_NAME = "recording.mcap"
#: The topic of the Foxglove 3-D scene.
SCENE_TOPIC = "scene"
#: Name of the MCAP metadata record holding the run's metadata.
META_NAME = "isapf"
#: JSON Schema dialect of every schema written.
DIALECT = "https://json-schema.org/draft/2020-12/schema"
#: Largest step `read_run` accepts (a hostile step number must not allocate terabytes).
MAX_STEPS = 10_000_000
