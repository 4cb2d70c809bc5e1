"""Opening a recording (ROS 1 bag, ROS 2 bag folder, or a single MCAP / SQLite file) through
``rosbags``, and the one-line errors a bad one gives.

Which reader is used is decided from the path, and checked against the file's first bytes, so a
file that is not what its name says is refused with that said rather than with the reader's
internal complaint:

- ``NAME.bag``: ROS 1 bag v2.0 (starts with ``#ROSBAG V2.0``);
- a folder with ``metadata.yaml``: a ROS 2 bag (its storage, SQLite 3 or MCAP, from the file);
- ``NAME.mcap``: one MCAP file of ROS 2 messages (starts with MCAP's magic);
- ``NAME.db3``: one ROS 2 SQLite 3 storage file.

A bag that carries no message definitions (older ROS 2 bags) is read with the standard types of
a default store (ROS 2 Humble; ROS 1 bags always carry theirs). A message type that is neither
defined in the bag nor standard cannot be decoded: :meth:`Bag.require_definition` says so, for
the topics a caller needs; the others are listed but never read.

Everything ``rosbags`` raises while reading a file (a damaged index, a bad checksum, a truncated
chunk, undecodable bytes) becomes an :class:`~pipeline.errors.InputFileError` naming the bag and
the problem on one line.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from contextlib import contextmanager, suppress
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

from pipeline.errors import InputFileError

ROS1_MAGIC = b"#ROSBAG V2.0"
MCAP_MAGIC = b"\x89MCAP0\r\n"
SQLITE_MAGIC = b"SQLite format 3\x00"
BAG_SUFFIXES = (".bag", ".mcap", ".db3")
"""Single-file recordings (besides a ROS 2 bag folder)."""

FORMATS = {".bag": "ros1", ".mcap": "mcap", ".db3": "ros2-sqlite3"}
_MAGIC = {".bag": ROS1_MAGIC, ".mcap": MCAP_MAGIC, ".db3": SQLITE_MAGIC}
_WHAT = {
    "ros1": "a ROS 1 bag",
    "mcap": "an MCAP file",
    "ros2-sqlite3": "a ROS 2 SQLite bag",
    "ros2": "a ROS 2 bag",
}

_HINTS = {
    "index looks damaged": "; it looks cut short (`rosbag reindex` can repair a ROS 1 bag)",
    "end magic is invalid": "; it looks cut short (`mcap recover` can repair an MCAP file)",
}
"""What to do about a reader's complaint that means the recording stopped mid-write."""

MAX_PROBLEM_CHARS = 300
"""A reader's message is cut to this length: one line, not a dump of the file's bytes."""


@dataclass(frozen=True)
class TopicSummary:
    """One topic of a recording."""

    topic: str
    msgtype: str
    count: int
    defined: bool
    """The bag defines the type, or it is a standard one: its messages can be decoded."""


@dataclass(frozen=True)
class BagSummary:
    """What :func:`list_topics` reports: the format, the time span and the topics."""

    path: Path
    format: str
    start_ns: int
    end_ns: int
    messages: int
    topics: list[TopicSummary]

    @property
    def duration_s(self) -> float:
        return max(0, self.end_ns - self.start_ns) / 1e9


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text if len(text) <= MAX_PROBLEM_CHARS else text[: MAX_PROBLEM_CHARS - 3] + "..."


def bag_format(path: Path, name: str | None = None) -> str:
    """``ros1``, ``ros2``, ``mcap`` or ``ros2-sqlite3`` for ``path``, or a one-line error: no
    such file, a folder that is not a ROS 2 bag, an unknown suffix, or a file whose first
    bytes are not its format's."""
    shown = name or str(path)
    if not path.exists():
        raise InputFileError(shown, "no such file or folder")
    if path.is_dir():
        if not (path / "metadata.yaml").is_file():
            raise InputFileError(shown, "a folder, but not a ROS 2 bag (it has no metadata.yaml)")
        return "ros2"
    suffix = path.suffix.lower()
    if suffix not in FORMATS:
        raise InputFileError(
            shown,
            f"unknown recording format {suffix or '(no suffix)'!r}; use a ROS 1 .bag, an .mcap, "
            "a ROS 2 .db3 or a ROS 2 bag folder",
        )
    fmt = FORMATS[suffix]
    magic = _MAGIC[suffix]
    try:
        with path.open("rb") as f:
            head = f.read(len(magic))
    except OSError as exc:
        raise InputFileError(shown, f"cannot be read ({exc.strerror or exc})") from exc
    if not head:
        raise InputFileError(shown, f"is empty, not {_WHAT[fmt]}")
    if head != magic:
        expected = magic.rstrip(b"\0")
        raise InputFileError(shown, f"not {_WHAT[fmt]} (it does not start with {expected!r})")
    return fmt


class RawMessage(NamedTuple):
    """One message as stored: its topic, its index among the topic's messages (from 0), the
    time it was logged (ns) and its serialised bytes."""

    topic: str
    index: int
    log_ns: int
    msgtype: str
    data: Any

    @property
    def where(self) -> str:
        """How an error or a warning names this message."""
        return f"topic {self.topic} message {self.index}"


class Bag:
    """An open recording: its connections by topic, their definitions, and its messages.

    Use :func:`open_bag`; every read goes through here so that whatever the reader raises
    becomes a one-line :class:`InputFileError`."""

    def __init__(self, reader: Any, path: Path, fmt: str, shown: str) -> None:
        self.reader = reader
        self.path = path
        self.format = fmt
        self.name = shown

    def error(self, problem: str) -> InputFileError:
        return InputFileError(self.name, problem)

    @property
    def is_ros1(self) -> bool:
        return self.format == "ros1"

    def topics(self) -> dict[str, str]:
        """Topic -> message type (``sensor_msgs/msg/PointCloud2`` style, ROS 1 too)."""
        out: dict[str, str] = {}
        for c in self.reader.connections:
            out.setdefault(c.topic, c.msgtype)
        return out

    def defined(self, msgtype: str) -> bool:
        return msgtype in self.reader.typestore.fielddefs

    def summary(self) -> BagSummary:
        counts: dict[str, int] = {}
        types = self.topics()
        for c in self.reader.connections:
            counts[c.topic] = counts.get(c.topic, 0) + int(c.msgcount)
        topics = [
            TopicSummary(t, types[t], counts[t], self.defined(types[t])) for t in sorted(types)
        ]
        try:
            start, end = int(self.reader.start_time), int(self.reader.end_time)
            total = int(self.reader.message_count)
        except Exception as exc:  # the reader's own metadata is damaged
            raise self.error(f"not readable ({_one_line(exc)})") from exc
        if not total:
            start = end = 0
        return BagSummary(self.path, self.format, start, end, total, topics)

    def require_definition(self, topic: str) -> str:
        """The message type of ``topic``, or an error if its messages cannot be decoded. A bag
        that defines some types but not a standard one it uses gets the standard definitions
        (rosbags reads only the bag's own when it has any)."""
        msgtype = self.topics()[topic]
        standard = _default_typestore(self.format)
        if not self.defined(msgtype) and msgtype in standard.fielddefs:
            have = self.reader.typestore.fielddefs
            self.reader.typestore.register(
                {k: v for k, v in standard.fielddefs.items() if k not in have}
            )
        if not self.defined(msgtype):
            raise self.error(
                f"topic {topic}: message type {msgtype} is not defined in the bag and is not a "
                "standard ROS type, so its messages cannot be decoded"
            )
        return msgtype

    def count(self, topics: Iterable[str]) -> int:
        wanted = set(topics)
        return sum(int(c.msgcount) for c in self.reader.connections if c.topic in wanted)

    def messages(self, topics: Iterable[str]) -> Iterator[RawMessage]:
        """The messages of ``topics``, undecoded, in log-time order."""
        wanted = set(topics)
        conns = [c for c in self.reader.connections if c.topic in wanted]
        if not conns:
            return
        seen = dict.fromkeys(wanted, 0)
        it = self.reader.messages(connections=conns)
        while True:
            try:
                conn, t, data = next(it)
            except StopIteration:
                return
            except Exception as exc:  # a truncated chunk, a bad checksum: the file is damaged
                raise self.error(f"damaged or truncated ({_one_line(exc)})") from exc
            index = seen[conn.topic]
            seen[conn.topic] = index + 1
            yield RawMessage(conn.topic, index, int(t), conn.msgtype, data)

    def decode(self, msg: RawMessage) -> Any:
        """A message from :meth:`messages` decoded; an error names the message."""
        try:
            return self.reader.deserialize(msg.data, msg.msgtype)
        except Exception as exc:
            raise self.error(
                f"{msg.where}: cannot be decoded as {msg.msgtype} ({_one_line(exc)})"
            ) from exc


def _default_typestore(fmt: str) -> Any:
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS1_NOETIC if fmt == "ros1" else Stores.ROS2_HUMBLE)


@contextmanager
def open_bag(path: Path | str, name: str | None = None) -> Iterator[Bag]:
    """The recording at ``path``, open for reading (see the module doc); ``name`` is what
    messages call it (default: the path)."""
    from rosbags.highlevel import AnyReader

    p = Path(path)
    fmt = bag_format(p, name)
    shown = name or str(p)
    try:
        reader = AnyReader([p], default_typestore=_default_typestore(fmt))
        reader.open()
    except Exception as exc:  # whatever rosbags makes of a bad file: a damaged index, ...
        problem = _one_line(exc)
        hint = next((h for key, h in _HINTS.items() if key in problem), "")
        raise InputFileError(shown, f"not readable as {_WHAT[fmt]} ({problem}){hint}") from exc
    try:
        yield Bag(reader, p, fmt, shown)
    finally:
        with suppress(Exception):  # closing a damaged file may fail again; the first error counts
            reader.close()


def list_topics(path: Path | str, name: str | None = None) -> BagSummary:
    """The recording's format, time span, and each topic's message type and count."""
    with open_bag(path, name) as bag:
        return bag.summary()


def format_summary(s: BagSummary) -> str:
    """The summary as the lines ``stalkbot ingest --list`` prints."""
    lines = [
        f"{s.path.name}: {_WHAT[s.format]}, {s.messages} messages, {s.duration_s:.3f} s "
        f"({s.start_ns / 1e9:.3f} .. {s.end_ns / 1e9:.3f})"
    ]
    if not s.topics:
        lines.append("  (no topics)")
    width = max((len(t.topic) for t in s.topics), default=0)
    twidth = max((len(t.msgtype) for t in s.topics), default=0)
    for t in s.topics:
        flag = "" if t.defined else "  (no definition: cannot be decoded)"
        lines.append(f"  {t.topic:<{width}}  {t.msgtype:<{twidth}}  {t.count:>8}{flag}")
    return "\n".join(lines)
