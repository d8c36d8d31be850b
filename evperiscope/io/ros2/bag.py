"""A ROS 2 bag (an MCAP or sqlite ``.db3`` file, or a bag directory) as one stream of messages.

A bag directory's storage files are read in order whatever
``storage_identifier`` says (real bags leave it empty).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

from ...errors import InputError
from ..source import TopicInfo
from .mcap_file import MCAP_MAGIC, _McapFile
from .messages import normalize_type

SQLITE_MAGIC = b"SQLite format 3\x00"


def _storage_files(path: Path) -> list[Path]:
    """The storage files of a bag file or bag directory, in order."""
    if not path.exists():
        raise InputError(f"no such file or directory: {path}")
    if not path.is_dir():
        return [path]
    files: list[Path] = []
    meta = path / "metadata.yaml"
    if meta.is_file():
        import yaml

        try:
            info = (yaml.safe_load(meta.read_text()) or {}).get("rosbag2_bagfile_information", {}) or {}
        except yaml.YAMLError as exc:
            raise InputError(f"{meta}: not valid YAML ({str(exc).splitlines()[0]})") from None
        for rel in info.get("relative_file_paths", []) or []:
            f = path / rel
            if f.is_file():
                files.append(f)
    if not files:
        files = sorted(list(path.glob("*.mcap")) + list(path.glob("*.db3")))
    if not files:
        raise InputError(f"{path}: directory holds no .mcap or .db3 bag")
    return files


def _kind(path: Path) -> str:
    try:
        with open(path, "rb") as fh:
            head = fh.read(16)
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc.strerror})") from None
    if head.startswith(MCAP_MAGIC):
        return "mcap"
    if head.startswith(SQLITE_MAGIC):
        return "db3"
    raise InputError(f"{path}: not a ROS 2 bag (neither MCAP nor sqlite3 storage)")


def rosbags_messages(reader, topics: set[str] | None, start_ns: int | None,
                     what: str) -> Iterator[tuple[str, str, int, bytes]]:
    """(topic, msgtype, record time ns, serialized bytes) of a rosbags reader (ROS 2 sqlite or ROS 1),
    from ``start_ns``; an error of the reader on damaged data is one InputError naming ``what``."""
    conns = [c for c in reader.connections if topics is None or c.topic in topics]
    if not conns:
        return
    kw = {} if start_ns is None else {"start": max(0, int(start_ns))}
    it = reader.messages(connections=conns, **kw)
    n = 0
    while True:
        try:
            conn, t_ns, raw = next(it)
        except StopIteration:
            return
        except Exception as exc:  # noqa: BLE001 - apsw / sqlite / decompressors raise many kinds on damaged data
            why = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            raise InputError(f"{what} unreadable after {n} messages ({why})") from None
        n += 1
        yield conn.topic, normalize_type(conn.msgtype), int(t_ns), raw


class _Db3File:
    """Access to one ROS 2 sqlite3 storage file through rosbags."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.truncated = None
        from rosbags.rosbag2 import Reader

        try:
            self._reader = Reader(path)
            self._reader.open()
        except Exception as exc:  # noqa: BLE001 - rosbags/sqlite raise many kinds; all mean "unusable file"
            raise InputError(f"{path}: cannot open as a ROS 2 sqlite3 bag ({str(exc).splitlines()[0]})") from None

    def topics(self) -> list[TopicInfo]:
        return [TopicInfo(c.topic, normalize_type(c.msgtype), int(c.msgcount)) for c in self._reader.connections]

    def event_samples(self, topic: str, k: int = 20) -> dict | None:
        """The first and last ``k`` messages of ``topic`` (by timestamp) and its message count, through
        sqlite's timestamp index (two small queries, no scan); None when that is not possible
        (compressed messages, an unexpected schema)."""
        import sqlite3

        if getattr(self._reader, "compression_mode", "") not in ("", None, "none"):
            return None
        n_msgs = sum(int(c.msgcount) for c in self._reader.connections if c.topic == topic)
        try:
            con = sqlite3.connect(f"file:{self.path}?mode=ro", uri=True)
        except sqlite3.Error:
            return None
        try:
            row = con.execute("SELECT id FROM topics WHERE name = ?", (topic,)).fetchone()
            if row is None:
                return {"head": [], "tail": [], "n_messages": 0}
            q = "SELECT data FROM messages WHERE topic_id = ? ORDER BY timestamp {0}, id {0} LIMIT ?"
            head = [bytes(r[0]) for r in con.execute(q.format("ASC"), (row[0], int(k)))]
            tail = [bytes(r[0]) for r in con.execute(q.format("DESC"), (row[0], int(k)))][::-1]
            # the topic's bytes: sqlite keeps each blob's length in its record header (no blob is read),
            # so the estimate can be per byte as for MCAP, not per message
            total = con.execute("SELECT SUM(LENGTH(data)) FROM messages WHERE topic_id = ?", (row[0],)).fetchone()[0]
        except sqlite3.Error:
            return None
        finally:
            con.close()
        return {"head": head, "tail": tail, "n_messages": n_msgs, "bytes_total": int(total or 0),
                "index": "sqlite blob lengths"}

    def messages(self, topics: set[str] | None, start_ns: int | None = None) -> Iterator[tuple[str, str, int, bytes]]:
        yield from rosbags_messages(self._reader, topics, start_ns, f"{self.path.name}: sqlite3 bag")

    def close(self) -> None:
        try:
            self._reader.close()
        except Exception:  # noqa: BLE001
            pass


class Bag:
    """A ROS 2 bag: one file (.mcap / .db3) or a bag directory of storage files."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.files = []
        for f in _storage_files(self.path):
            self.files.append(_McapFile(f) if _kind(f) == "mcap" else _Db3File(f))

    @property
    def format(self) -> str:
        kinds = {"mcap" if isinstance(f, _McapFile) else "ros2-db3" for f in self.files}
        return "+".join(sorted(kinds))

    def topics(self) -> list[TopicInfo]:
        merged: dict[str, TopicInfo] = {}
        for f in self.files:
            for t in f.topics():
                if t.name in merged:
                    merged[t.name].count += t.count
                else:
                    merged[t.name] = TopicInfo(t.name, t.msgtype, t.count)
        return list(merged.values())

    def messages(self, topics: set[str] | None = None, start_ns: int | None = None,
                 workers: int = 1) -> Iterator[tuple[str, str, int, bytes]]:
        """(topic, msgtype, log_time_ns, cdr bytes); ``start_ns`` skips messages logged before it;
        ``workers`` > 1 decompresses MCAP chunks ahead in that many threads."""
        for f in self.files:
            if isinstance(f, _McapFile):
                yield from f.messages(topics, start_ns=start_ns, workers=workers)
            else:
                yield from f.messages(topics, start_ns=start_ns)

    def event_samples(self, topic: str) -> dict | None:
        """``{"head", "tail", "n_messages"}`` of ``topic`` over the storage files (head from the first
        file holding the topic, tail from the last), without a scan; None when a file has no usable
        summary / index."""
        parts = []
        for f in self.files:
            part = f.event_samples(topic)
            if part is None:
                return None
            parts.append(part)
        held = [q for q in parts if q["head"] or q["tail"]]
        out = {"head": held[0]["head"] if held else [], "tail": held[-1]["tail"] if held else [],
               "n_messages": sum(q["n_messages"] for q in parts)}
        if all("bytes_total" in q for q in held):
            out["bytes_total"] = sum(q["bytes_total"] for q in held)
        return out

    def truncation(self) -> dict | None:
        """How much was lost if a storage file was cut (None when intact or not yet read)."""
        cuts = [f.truncated for f in self.files if f.truncated]
        if not cuts:
            return None
        return {"lost_bytes": sum(c["lost_bytes"] for c in cuts), "read_bytes": sum(c["read_bytes"] for c in cuts),
                "messages": sum(c["messages"] for c in cuts),
                "est_lost_messages": sum(c["est_lost_messages"] or 0 for c in cuts)}

    def truncation_message(self) -> str | None:
        cut = self.truncation()
        if cut is None:
            return None
        est = f" (about {cut['est_lost_messages']} messages)" if cut["est_lost_messages"] else ""
        return (f"{self.path.name}: truncated MCAP: {cut['lost_bytes']} of "
                f"{cut['lost_bytes'] + cut['read_bytes']} bytes unreadable{est}; "
                f"read {cut['messages']} messages before the cut")

    def close(self) -> None:
        for f in self.files:
            if isinstance(f, _Db3File):
                f.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _file_identity(path: Path) -> tuple:
    st = path.stat()
    return str(path), st.st_size, st.st_mtime_ns


def list_topics(path: str | Path) -> list[TopicInfo]:
    """Topics of a bag with message type and message count."""
    with Bag(path) as bag:
        return bag.topics()


def _topics_line(topics: list[TopicInfo]) -> str:
    return ", ".join(f"{t.name} ({t.msgtype})" for t in topics) or "none"
