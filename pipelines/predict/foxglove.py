"""Predicted sets over the traffic they predict, as Foxglove scenes in an MCAP file.

One `foxglove.SceneUpdate` (protobuf, from the `foxglove-schemas-protobuf` package) per
predicted lattice step of a log, on the topic `/ers/<log_id>/scene`, at log time t (ns since
the log's first timestamp). Each update first deletes every entity, then holds the full scene:
one entity per agent pose at that step (`agent/<agent_id>`, a vehicle-sized cube along its
heading) and one per prediction and alpha (`set/<agent_id>/<alpha>`, one flat cube per future
step), so a viewer shows exactly the step's predictions. The frame id is `world`.
"""

from __future__ import annotations

import math
import os
import tempfile
from pathlib import Path

import numpy as np
import polars as pl

#: what a pose cube looks like (m): a passenger car; the sets are drawn this thin
VEHICLE_SIZE = (4.5, 1.8, 1.5)
SET_HEIGHT = 0.05
#: RGBA per scored mode; other modes (none today) get grey
COLOURS = {"lane_keep": (0.2, 0.6, 1.0, 0.25), "lane_change": (1.0, 0.5, 0.1, 0.25),
           "lane_change_left": (1.0, 0.5, 0.1, 0.25), "lane_change_right": (0.9, 0.2, 0.6, 0.25)}
POSE_COLOUR = (0.9, 0.9, 0.9, 0.9)
FRAME_ID = "world"


def topic(log_id: str) -> str:
    return f"/ers/{log_id}/scene"


class SceneWriter:
    """An MCAP file of scene updates, written log by log (`add_log`), closed by `close`."""

    def __init__(self, sink):
        from mcap_protobuf.writer import Writer

        self._writer = Writer(sink)
        self.updates = 0

    def add_log(self, log_id: str, poses: pl.DataFrame, predictions: pl.DataFrame,
                dt: float) -> int:
        """Write one update per predicted time of a log; returns the number written.

        `poses`: the log's frames (every agent's pose at the update's lattice step, the sample
        nearest to it within dt/2); `predictions`: its `predictions` rows."""
        from foxglove_schemas_protobuf.SceneEntityDeletion_pb2 import SceneEntityDeletion
        from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

        pose = poses.select("agent_id", "t", "x", "y", "heading").with_columns(
            k=(pl.col("t") / dt).round().cast(pl.Int64),
            _off=((pl.col("t") / dt).round() * dt - pl.col("t")).abs())
        pose = pose.sort("agent_id", "k", "_off").unique(["agent_id", "k"], keep="first")
        preds = predictions.with_columns(k=(pl.col("t") / dt).round().cast(pl.Int64))
        pose_by_k = {k[0]: g for k, g in pose.partition_by("k", as_dict=True).items()}
        written = 0
        for (k,), group in sorted(preds.partition_by("k", as_dict=True).items()):
            t = float(group["t"][0])
            stamp = int(round(t * 1e9))
            update = SceneUpdate()
            gone = update.deletions.add()
            gone.type = SceneEntityDeletion.Type.ALL
            _timestamp(gone.timestamp, stamp)
            here = pose_by_k.get(k)
            if here is not None:
                for agent, x, y, h in here.select("agent_id", "x", "y", "heading").iter_rows():
                    entity = _entity(update, f"agent/{agent}", stamp)
                    _cube(entity, x, y, h, VEHICLE_SIZE, POSE_COLOUR)
            for agent, alpha, mode, yaw, xs, ys, hls, hws in group.select(
                    "agent_id", "alpha", "mode", "yaw", "x", "y", "half_length",
                    "half_width").iter_rows():
                entity = _entity(update, f"set/{agent}/{alpha:g}", stamp)
                colour = COLOURS.get(mode, (0.6, 0.6, 0.6, 0.25))
                for x, y, hl, hw in zip(xs, ys, hls, hws):
                    _cube(entity, x, y, yaw, (max(2 * hl, 1e-3), max(2 * hw, 1e-3), SET_HEIGHT),
                          colour)
            self._writer.write_message(topic(log_id), update, log_time=stamp,
                                       publish_time=stamp)
            written += 1
        self.updates += written
        return written

    def close(self) -> None:
        self._writer.finish()


def _timestamp(msg, ns: int) -> None:
    msg.seconds, msg.nanos = divmod(int(ns), 1_000_000_000)


def _entity(update, entity_id: str, stamp: int):
    entity = update.entities.add()
    entity.id = entity_id
    entity.frame_id = FRAME_ID
    _timestamp(entity.timestamp, stamp)
    return entity


def _cube(entity, x: float, y: float, yaw: float, size: tuple, colour: tuple) -> None:
    cube = entity.cubes.add()
    cube.pose.position.x, cube.pose.position.y, cube.pose.position.z = x, y, size[2] / 2
    cube.pose.orientation.z = math.sin(yaw / 2)
    cube.pose.orientation.w = math.cos(yaw / 2)
    cube.size.x, cube.size.y, cube.size.z = size
    cube.color.r, cube.color.g, cube.color.b, cube.color.a = colour


def write_mcap(path: str | Path, logs, dt: float) -> int:
    """`logs`: (log_id, poses, predictions) triples; the MCAP is written through a temporary
    file and renamed, so it is never seen half-written. Returns the updates written."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            writer = SceneWriter(fh)
            for log_id, poses, preds in logs:
                writer.add_log(log_id, poses, preds, dt)
            writer.close()
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, _file_mode())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return writer.updates


def _file_mode() -> int:
    """The mode a plain `open()` would give (mkstemp's 0600 honours no umask)."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


def expected_entities(poses: pl.DataFrame, predictions: pl.DataFrame, dt: float) -> np.ndarray:
    """Entities per update (sorted by time): agents with a pose at the step plus predictions x
    alphas; for tests and viewers that check what they got."""
    k = (predictions["t"] / dt).round().cast(pl.Int64)
    sets = predictions.with_columns(k=k).group_by("k").agg(
        pl.struct("agent_id", "alpha").n_unique().alias("n")).sort("k")
    pk = poses.with_columns(k=(pl.col("t") / dt).round().cast(pl.Int64)).group_by("k").agg(
        pl.col("agent_id").n_unique().alias("p"))
    both = sets.join(pk, on="k", how="left").with_columns(pl.col("p").fill_null(0))
    return (both["n"] + both["p"]).to_numpy()
