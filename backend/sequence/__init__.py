"""Image sequences: every frame reconstructed, in parallel on Dask.

    frames.py   the frames of ``[sequence]``: each camera's file (or page), which frames exist, one frame read
    cluster.py  the Dask cluster: a scheduler's address, local workers planned and started, Ctrl-C
    task.py     one frame's task on a worker (operators kept per process) and its files as one set
    run.py      the run: ``sequence.json``, held gains and noise, every frame submitted and written

``reconstruct_sequence(scene, out)`` is the entry point; ``check_sequence`` says before any
work what it would refuse about the frames.
"""
from .cluster import (
                      CONNECT_TIMEOUT_S,
                      WORKER_BASE_BYTES,
                      CtrlC,
                      check_scheduler_address,
                      connect_scheduler,
                      local_worker_env,
                      plan_workers,
                      start_cluster,
                      worker_bytes,
)
from .frames import Missing, SequenceError, check_sequence, frame_numbers, frame_source, held_scene, load_frame, scan
from .run import (
                      SEQUENCE_JSON,
                      SEQUENCE_VERSION,
                      SequenceRun,
                      held_scene_from_record,
                      read_record,
                      reconstruct_sequence,
                      sequence_fingerprint,
)
from .task import FRAME_FILES, FrameJob, frame_files, frame_task, write_frame_set

__all__ = ["CONNECT_TIMEOUT_S", "FRAME_FILES", "SEQUENCE_JSON", "SEQUENCE_VERSION", "WORKER_BASE_BYTES", "CtrlC",
           "FrameJob", "Missing", "SequenceError", "SequenceRun", "check_scheduler_address", "check_sequence",
           "connect_scheduler", "frame_files", "frame_numbers", "frame_source", "frame_task", "held_scene",
           "held_scene_from_record", "load_frame", "local_worker_env", "plan_workers", "read_record",
           "reconstruct_sequence", "scan", "sequence_fingerprint", "start_cluster", "worker_bytes",
           "write_frame_set"]
