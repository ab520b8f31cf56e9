"""Run files: one experiment run = one MCAP file (DESIGN.md §6; the format in docs/runfile.md).

Format ``lmee-run`` version 3 (version 1 and 2 archives read the same way):

* MCAP header profile ``lmee-run``; zstd-compressed chunks. The camera channels
  (``/camera/image``, ``/camera/calibration_image``) are protobuf ``foxglove.RawImage``
  with the official schema (binary mono8 pixels, v3; JSON with base64 in v1–v2); every
  other channel has ``message_encoding = "json"`` and a JSON Schema. Where a Foxglove
  well-known schema fits, its name and fields are used, so a run opens in Foxglove:
  ``/rig/event`` is ``foxglove.Log`` with extra fields. :meth:`RunReader.image` decodes a
  frame of any version.
* Metadata records ``run``, ``rig``, ``hand``, ``calibration``: MCAP metadata are string
  maps, so every value is stored JSON-encoded (``"40"``, ``"\\"sim\\""``, ``"[1, 2]"``)
  and the reader decodes it back.
* Log times never decrease in file order (v2): a message is logged when the recorder
  writes it; its own time (a frame's: the start of its exposure) is its ``timestamp``,
  which readers pair by (:func:`stamp_ns`). In v1 the two were equal, and a frame could
  follow messages with later log times.
* The writer (:mod:`lmee.runfile.writer`) writes ``NAME.part.mcap`` and, on close,
  finishes the file (summary, indexes), fsyncs it and links it to ``NAME.mcap`` — never
  over an existing file. On an exception inside ``with RunWriter(...)`` it records the
  fault as an event, finishes the file and keeps it as ``NAME.failed.mcap``. A crash
  leaves ``NAME.part.mcap``; :func:`recover_run` rewrites its complete records.
* The reader (:mod:`lmee.runfile.reader`) scans the file linearly, so it reads unfinished
  files without a summary; a truncated tail ends the scan and is reported
  (:attr:`RunReader.problem`), corrupt input raises :class:`RunFileError` naming the file.
  Recovery uses the same scan.
"""

from lmee.runfile.reader import RecoveryReport, RunMessage, RunReader, recover_run, truth_table
from lmee.runfile.schema import (FORMAT_VERSION, IMAGE_TOPICS, METADATA_NAMES, PROFILE, SCHEMAS, TOPICS,
                                 RunFileError, failed_path_for, final_path_for, kept_failed_for, image_from_json, image_from_message,
                                 image_from_protobuf, image_json, image_protobuf, part_path_for, stamp_ns)
from lmee.runfile.writer import RunWriter

__all__ = ["FORMAT_VERSION", "PROFILE", "TOPICS", "IMAGE_TOPICS", "SCHEMAS", "image_protobuf", "image_from_protobuf", "METADATA_NAMES", "RunFileError", "RunWriter",
           "RunReader", "RunMessage", "RecoveryReport", "recover_run", "truth_table", "image_json", "image_from_message",
           "image_from_json", "stamp_ns", "final_path_for", "part_path_for", "failed_path_for", "kept_failed_for"]
