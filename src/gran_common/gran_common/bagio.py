"""Episode bags and crash-safe bag writing with `rosbags` (rosbag2, MCAP), no ROS runtime.

- `BagWriter`: rosbag2 writer (MCAP by default) that closes an MCAP chunk and flushes the file
  after every message, so a process killed with SIGKILL leaves every message written so far
  on disk; `recover_bag` turns such a cut-off bag (no metadata.yaml, no MCAP footer) back
  into a complete one.
- `write_episode` / `read_episode`: the dataset episode layout of docs/ARCHITECTURE.md.
- `read_messages`: iterate over the deserialised messages of a bag (recovering it first if
  it was cut off).
"""
from __future__ import annotations

import io
import json
import os
import shutil
import struct
import tempfile
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.rosbag2 import Reader, Writer
from rosbags.rosbag2.enums import StoragePlugin
from rosbags.rosbag2.storage_mcap import McapWriter
from rosbags.rosbag2.storage_sqlite3 import Sqlite3Writer

from gran_common import topics
from gran_common.cloud import decode_xy, encode_xy
from gran_common.timing import step_to_ns
from gran_common.typestore import typestore


class BagError(RuntimeError):
    """A bag that cannot be read or written as asked (the message says why)."""


class _FlushingMcapWriter(McapWriter):
    """MCAP storage that writes each message as its own chunk and flushes it to the OS."""

    def write(self, connection: Any, timestamp: int, data: bytes | memoryview) -> None:
        super().write(connection, timestamp, data)
        self.close_chunk()
        self.bio.flush()

    def add_connection(self, connection: Any, offered_qos_profiles: str) -> None:
        super().add_connection(connection, offered_qos_profiles)
        self.close_chunk()  # schema and channel records reach the disk before any message
        self.bio.flush()


class BagWriter(Writer):
    """rosbag2 (version 9) writer; storage "mcap" (default, crash-safe) or "sqlite3".

    compression "zstd" (MCAP only): each chunk (one per message) is zstd-compressed, which a
    plain rosbags Reader and `recover_bag` both read; "none" writes uncompressed chunks."""

    STORAGE_PLUGINS = {StoragePlugin.MCAP: _FlushingMcapWriter,
                       StoragePlugin.SQLITE3: Sqlite3Writer}

    def __init__(self, path: str | Path, storage: str = "mcap",
                 compression: str = "none") -> None:
        plugins = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}
        if storage not in plugins:
            raise BagError(f"storage {storage!r} is not supported; use one of {sorted(plugins)}")
        if compression not in ("none", "zstd"):
            raise BagError(f"compression {compression!r} is not supported; use 'zstd' or "
                           "'none'")
        super().__init__(Path(path), version=9, storage_plugin=plugins[storage])
        if compression == "zstd" and storage == "mcap":
            from rosbags.rosbag2.enums import CompressionFormat, CompressionMode
            self.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        self._conns: dict[str, Any] = {}

    def topic(self, name: str, msgtype: str, qos: Sequence[Any] = ()) -> Any:
        """Return the connection of `name`, adding it (typed from the typestore) if new."""
        if name not in self._conns:
            self._conns[name] = self.add_connection(
                name, msgtype, typestore=typestore(), offered_qos_profiles=list(qos))
        return self._conns[name]

    def write_msg(self, name: str, msgtype: str, t_ns: int, msg: Any) -> None:
        """Serialise a rosbags message object to CDR and write it on topic `name`."""
        conn = self.topic(name, msgtype)
        self.write(conn, int(t_ns), typestore().serialize_cdr(msg, msgtype))


# --------------------------------------------------------------------------------------------
# rosbags message objects (the typestore's dataclasses)

def _types() -> Any:
    return typestore().types


def make_header(t_ns: int, frame_id: str) -> Any:
    T = _types()
    return T["std_msgs/msg/Header"](
        stamp=T["builtin_interfaces/msg/Time"](sec=t_ns // 10**9, nanosec=t_ns % 10**9),
        frame_id=frame_id)


def make_cloud(positions: np.ndarray, t_ns: int, frame_id: str = topics.FRAME_BOX) -> Any:
    """rosbags PointCloud2 of positions [n, 2] (box frame, metres)."""
    T = _types()
    lay = encode_xy(positions)
    fields = [T["sensor_msgs/msg/PointField"](name=n, offset=o, datatype=d, count=c)
              for n, o, d, c in lay.fields]
    return T["sensor_msgs/msg/PointCloud2"](
        header=make_header(t_ns, frame_id), height=lay.height, width=lay.width, fields=fields,
        is_bigendian=lay.is_bigendian, point_step=lay.point_step, row_step=lay.row_step,
        data=np.frombuffer(lay.data, dtype=np.uint8), is_dense=lay.is_dense)


def cloud_positions(msg: Any) -> np.ndarray:
    """Positions [n, 2] of a (rosbags or rclpy) PointCloud2."""
    return decode_xy(msg.fields, msg.data, msg.point_step, msg.width, msg.height,
                     msg.is_bigendian)


# --------------------------------------------------------------------------------------------
# Episodes

@dataclass
class EpisodeData:
    """One episode as arrays (see docs/ARCHITECTURE.md, "Episodes").

    positions [F, n, 2] m (box frame), box_pos [F, 2] m (world), box_vel [F, 2] m/s,
    box_acc [F, 2] m/s^2 (acceleration over the frame ending at each frame), accel [F-1] m/s^2
    (command of step k, applied from frame k to k+1), walls [n_b, 2] m (box frame), info dict.
    """

    positions: np.ndarray
    box_pos: np.ndarray
    box_vel: np.ndarray
    accel: np.ndarray
    walls: np.ndarray
    info: dict = field(default_factory=dict)
    box_acc: np.ndarray | None = None

    @property
    def num_frames(self) -> int:
        return int(self.positions.shape[0])

    @property
    def num_particles(self) -> int:
        return int(self.positions.shape[1])


INFO_FIELDS = ("episode_id", "material", "num_particles", "num_frames", "settle_frames",
               "frame_dt", "box_width", "box_height", "frequency", "amplitude", "seed")


def write_episode(path: str | Path, ep: EpisodeData) -> None:
    """Write an episode bag (MCAP) at `path` (a new directory); atomic: written to a temporary
    directory first and renamed, so a half-written episode never looks finished."""
    path = Path(path)
    if path.exists():
        raise BagError(f"{path} exists already, not overwriting")
    F, n = ep.positions.shape[:2]
    if ep.box_pos.shape != (F, 2) or ep.box_vel.shape != (F, 2) or ep.accel.shape != (F - 1,):
        raise BagError(f"inconsistent episode arrays: positions {ep.positions.shape}, box_pos "
                       f"{ep.box_pos.shape}, box_vel {ep.box_vel.shape}, accel {ep.accel.shape}")
    info = dict(ep.info)
    dt = float(info.get("frame_dt", topics.FRAME_DT))
    settle = int(info.get("settle_frames", 0))
    box_acc = ep.box_acc if ep.box_acc is not None else np.vstack(
        [np.zeros((1, 2)), np.column_stack([ep.accel, np.zeros(F - 1)])])
    T = _types()
    staging = path.with_name("." + path.name + ".partial")
    if staging.exists():
        shutil.rmtree(staging)
    staging.mkdir(parents=True)
    tmp = staging / path.name
    with BagWriter(tmp) as w:
        cfg = info.get("config", {})
        w.set_custom_data("gran/episode", json.dumps(_jsonable(info)))
        w.write_msg(topics.EPISODE_INFO, topics.TOPIC_TYPES[topics.EPISODE_INFO], 0,
                    T["gran_msgs/msg/EpisodeInfo"](
                        header=make_header(0, topics.FRAME_WORLD),
                        episode_id=str(info.get("episode_id", path.name)),
                        material=str(info.get("material", "")),
                        num_particles=n, num_frames=F, settle_frames=settle, frame_dt=dt,
                        box_width=float(info.get("box_width", 0.0)),
                        box_height=float(info.get("box_height", 0.0)),
                        frequency=float(info.get("frequency", 0.0)),
                        amplitude=float(info.get("amplitude", 0.0)),
                        seed=int(info.get("seed", 0)),
                        config_json=json.dumps(_jsonable(cfg))))
        w.write_msg(topics.WALLS, topics.TOPIC_TYPES[topics.WALLS], 0, make_cloud(ep.walls, 0))
        width = float(info.get("box_width", 0.0))
        height = float(info.get("box_height", 0.0))
        for k in range(F):
            t = step_to_ns(k, dt)
            w.write_msg(topics.CLOUD, topics.TOPIC_TYPES[topics.CLOUD], t,
                        make_cloud(ep.positions[k], t))
            w.write_msg(topics.BOX_STATE, topics.TOPIC_TYPES[topics.BOX_STATE], t,
                        T["gran_msgs/msg/BoxState"](
                            header=make_header(t, topics.FRAME_WORLD), step=k,
                            x=float(ep.box_pos[k, 0]), y=float(ep.box_pos[k, 1]),
                            vx=float(ep.box_vel[k, 0]), vy=float(ep.box_vel[k, 1]),
                            ax=float(box_acc[k, 0]), ay=float(box_acc[k, 1]),
                            width=width, height=height))
            if k < F - 1:
                w.write_msg(topics.BOX_COMMAND, topics.TOPIC_TYPES[topics.BOX_COMMAND], t,
                            make_command(k, float(ep.accel[k]), t, mode=4))
    os.replace(tmp, path)
    staging.rmdir()


def make_command(step: int, accel: float, t_ns: int, mode: int, feedforward: float | None = None,
                 feedback: float = 0.0, clipped: bool = False,
                 nominal_state: np.ndarray | None = None) -> Any:
    """rosbags BoxCommand."""
    T = _types()
    return T["gran_msgs/msg/BoxCommand"](
        header=make_header(t_ns, topics.FRAME_WORLD), step=step, accel_x=accel,
        feedforward=accel if feedforward is None else feedforward, feedback=feedback,
        clipped=clipped, mode=mode,
        nominal_state=np.asarray([] if nominal_state is None else nominal_state, dtype=np.float64))


def episode_custom_info(path: str | Path) -> dict:
    """The whole info dict that `write_episode` stores in the bag's custom data
    ("gran/episode" in metadata.yaml: also the keys the EpisodeInfo message has no field
    for, e.g. the plan and target of an on-policy episode); {} when absent or unreadable."""
    import yaml

    meta = Path(path) / "metadata.yaml"
    try:
        doc = yaml.safe_load(meta.read_text())
        raw = doc["rosbag2_bagfile_information"]["custom_data"]["gran/episode"]
        info = json.loads(raw)
    except (OSError, KeyError, TypeError, ValueError, yaml.YAMLError):
        return {}
    return info if isinstance(info, dict) else {}


def read_episode(path: str | Path) -> EpisodeData:
    """Read an episode bag written by `write_episode` (or recorded from the simulator node).

    ``info`` holds the EpisodeInfo message's fields, and the other keys of the info that
    `write_episode` stored (:func:`episode_custom_info`)."""
    path = Path(path)
    clouds: dict[int, np.ndarray] = {}
    states: dict[int, Any] = {}
    cmds: dict[int, float] = {}
    walls = np.zeros((0, 2))
    info: dict = {}
    dt = topics.FRAME_DT
    for topic, _, _, msg in read_messages(path, [topics.EPISODE_INFO, topics.WALLS, topics.CLOUD,
                                                 topics.BOX_STATE, topics.BOX_COMMAND]):
        if topic == topics.EPISODE_INFO:
            info = {f: getattr(msg, f) for f in INFO_FIELDS}
            info["config"] = json.loads(msg.config_json) if msg.config_json else {}
            dt = float(msg.frame_dt) or dt
        elif topic == topics.WALLS:
            walls = cloud_positions(msg)
        elif topic == topics.CLOUD:
            t = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
            clouds[int(round(t / dt))] = cloud_positions(msg)
        elif topic == topics.BOX_STATE:
            states[int(msg.step)] = msg
        elif topic == topics.BOX_COMMAND:
            cmds[int(msg.step)] = float(msg.accel_x)
    if not clouds:
        raise BagError(f"{path}: no {topics.CLOUD} messages")
    F = max(clouds) + 1
    missing = [k for k in range(F) if k not in clouds or k not in states]
    if missing:
        raise BagError(f"{path}: frames {missing[:10]} lack a cloud or a box state")
    box_pos = np.array([[states[k].x, states[k].y] for k in range(F)])
    box_vel = np.array([[states[k].vx, states[k].vy] for k in range(F)])
    box_acc = np.array([[states[k].ax, states[k].ay] for k in range(F)])
    accel = np.array([cmds.get(k, box_acc[k + 1, 0]) for k in range(F - 1)])
    info = {**{k: v for k, v in episode_custom_info(path).items() if k not in info}, **info}
    return EpisodeData(positions=np.stack([clouds[k] for k in range(F)]), box_pos=box_pos,
                       box_vel=box_vel, accel=accel, walls=walls, info=info, box_acc=box_acc)


# --------------------------------------------------------------------------------------------
# Reading, and recovery of cut-off bags

def is_complete(path: str | Path) -> bool:
    """True if `path` is a closed rosbag2 directory (has metadata.yaml)."""
    return (Path(path) / "metadata.yaml").is_file()


def read_messages(path: str | Path, topic_filter: Iterable[str] | None = None
                  ) -> Iterator[tuple[str, str, int, Any]]:
    """Yield (topic, msgtype, log time ns, message) in log-time order.

    A bag cut off by a kill (no metadata.yaml) is recovered first (see `recover_bag`), in a
    temporary copy: the bag itself is not changed. Raises BagError for an unreadable bag.
    Types the typestore does not know are registered from the bag's own definitions.
    """
    path = Path(path)
    if not path.exists():
        raise BagError(f"bag {path} does not exist")
    if not path.is_dir():
        raise BagError(f"bag {path} is not a directory (a rosbag2 bag is a directory with "
                       "metadata.yaml and .mcap files)")
    if not is_complete(path):  # recovered into a temporary copy: the input stays as it is
        with tempfile.TemporaryDirectory(prefix="gran_recover_") as tmp:
            copy = Path(tmp) / path.name
            shutil.copytree(path, copy)
            try:
                recover_bag(copy)
            except (BagError, OSError, ValueError, struct.error) as err:
                raise BagError(f"bag {path} is incomplete (no metadata.yaml) and cannot be "
                               f"recovered: {str(err).replace(str(copy), str(path))}") from err
            yield from read_messages(copy, topic_filter)
        return
    wanted = set(topic_filter) if topic_filter is not None else None
    store = typestore()
    try:
        with Reader(path) as reader:
            _register_bag_types(reader.connections)
            conns = [c for c in reader.connections if wanted is None or c.topic in wanted]
            for conn, t_ns, raw in reader.messages(connections=conns):
                yield conn.topic, conn.msgtype, t_ns, store.deserialize_cdr(raw, conn.msgtype)
    except BagError:
        raise
    except Exception as err:  # noqa: BLE001 - rosbags/mcap raise many types for bad files
        raise BagError(f"bag {path} cannot be read ({type(err).__name__}: {err}); is it a "
                       "complete rosbag2 directory (metadata.yaml + .mcap)?") from err


def _register_bag_types(connections: Sequence[Any]) -> None:
    store = typestore()
    for c in connections:
        if c.msgtype not in store.types and c.msgdef and c.msgdef.data:
            store.register(get_types_from_msgdef(c.msgdef.data, c.msgtype))


def get_types_from_msgdef(text: str, msgtype: str) -> dict:
    from rosbags.typesys import get_types_from_msg
    return get_types_from_msg(text, msgtype)


def recover_bag(path: str | Path) -> int:
    """Make a bag cut off by a kill readable; return the number of messages kept.

    Scans the MCAP file record by record (schemas, channels, and the uncompressed chunks the
    `BagWriter` writes, one per message), stops at the first incomplete record, and rewrites
    the messages into a complete bag in the same directory. The cut-off file is kept as
    `<name>.mcap.cutoff`. Raises BagError if there is nothing to recover.
    """
    path = Path(path)
    if is_complete(path):
        return -1
    files = sorted(path.glob("*.mcap"))
    if not files:
        raise BagError(f"{path}: no metadata.yaml and no .mcap file to recover from")
    schemas, channels, messages = _scan_mcap(files[0].read_bytes())
    cut = files[0].with_name(files[0].name + ".cutoff")
    os.replace(files[0], cut)
    staging = path.with_name("." + path.name + ".recovering")
    if staging.exists():
        shutil.rmtree(staging)
    staging.mkdir(parents=True)
    tmp = staging / path.name
    with Writer(tmp, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conns = {}
        for cid, (topic, sid, meta) in channels.items():
            name, encoding, text = schemas[sid]
            qos = _qos_from_meta(meta)
            conns[cid] = w.add_connection(topic, name, msgdef=text,
                                          rihs01=_rihs01(name, text),
                                          offered_qos_profiles=qos)
        for cid, t_ns, data in messages:
            if cid in conns:
                w.write(conns[cid], t_ns, data)
    for f in tmp.iterdir():
        os.replace(f, path / f.name)
    tmp.rmdir()
    staging.rmdir()
    return len(messages)


def _rihs01(name: str, text: str) -> str:
    store = typestore()
    if name not in store.types:
        store.register(get_types_from_msgdef(text, name))
    return store.hash_rihs01(name)


def _qos_from_meta(meta: dict[str, str]) -> list:
    text = meta.get("offered_qos_profiles", "")
    if not text:
        return []
    try:
        from rosbags.rosbag2.metadata import parse_qos
        return parse_qos(text)
    except Exception:  # noqa: BLE001  (QoS metadata is advisory; keep the messages)
        return []


def _scan_mcap(buf: bytes) -> tuple[dict, dict, list]:
    """Parse MCAP records (top level and inside uncompressed chunks) until the data ends or a
    record is incomplete. Returns schemas {id: (name, encoding, text)}, channels
    {id: (topic, schema_id, metadata)}, messages [(channel_id, log_time, data)]."""
    magic = b"\x89MCAP0\r\n"
    if not buf.startswith(magic):
        raise BagError("not an MCAP file (bad magic)")
    schemas: dict[int, tuple[str, str, str]] = {}
    channels: dict[int, tuple[str, int, dict[str, str]]] = {}
    messages: list[tuple[int, int, bytes]] = []

    def records(b: bytes, pos: int, end: int) -> Iterator[tuple[int, bytes]]:
        while pos + 9 <= end:
            op = b[pos]
            (length,) = struct.unpack_from("<Q", b, pos + 1)
            if pos + 9 + length > end:
                return  # cut off mid-record
            yield op, b[pos + 9:pos + 9 + length]
            pos += 9 + length

    def string(r: io.BytesIO) -> str:
        (n,) = struct.unpack("<I", r.read(4))
        return r.read(n).decode()

    def handle(op: int, body: bytes) -> None:
        r = io.BytesIO(body)
        if op == 0x03:  # schema
            (sid,) = struct.unpack("<H", r.read(2))
            name, enc = string(r), string(r)
            (n,) = struct.unpack("<I", r.read(4))
            schemas[sid] = (name, enc, r.read(n).decode())
        elif op == 0x04:  # channel
            cid, sid = struct.unpack("<HH", r.read(4))
            topic, _enc = string(r), string(r)
            (mlen,) = struct.unpack("<I", r.read(4))
            meta, end = {}, r.tell() + mlen
            while r.tell() < end:
                k = string(r)
                meta[k] = string(r)
            channels[cid] = (topic, sid, meta)
        elif op == 0x05:  # message
            cid, _seq, log_time, _pub = struct.unpack("<HIQQ", r.read(22))
            messages.append((cid, log_time, r.read()))
        elif op == 0x06:  # chunk
            _s, _e, usize, _crc = struct.unpack("<QQQI", r.read(28))
            comp = string(r)
            (clen,) = struct.unpack("<Q", r.read(8))
            data = r.read(clen)
            if comp == "zstd":  # the recorder's default chunk compression
                from rosbags.rosbag2.storage_mcap import zstd
                data = zstd.decompress(data)
            elif comp:
                raise BagError(f"compressed chunk ({comp!r}) cannot be recovered")
            for op2, body2 in records(data, 0, len(data)):
                handle(op2, body2)

    start = len(magic)
    for op, body in records(buf, start, len(buf)):
        if op == 0x0F or op == 0x02:  # data end / footer
            break
        handle(op, body)
    if not messages and not channels:
        raise BagError("nothing to recover: no channel or message record is complete")
    return schemas, channels, messages


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    return obj
