"""Damaged bags: MCAP chunk, data-section and summary CRCs, sqlite3 integrity; replay and
replay-plan refuse a damaged bag with a non-zero exit and publish nothing."""

from __future__ import annotations

import argparse
import sqlite3
import struct
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag2 import Reader, StoragePlugin, Writer

from darhp.comms import codec
from darhp.comms.bagcheck import MCAP_MAGIC, add_mcap_checksums, verify_bag
from darhp.comms.errors import BagError
from darhp.planner.cloud import RgbCloud
from darhp.planner.geometry import Pose, StampedPose


def _write_bag(path: Path, storage: str = "mcap", sealed: bool = True) -> Path:
    ts = codec.typestore()
    plugin = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}[storage]
    rng = np.random.default_rng(0)
    cloud = RgbCloud(
        rng.uniform(-20, 20, (4000, 3)).astype(np.float32),
        rng.integers(0, 256, (4000, 3), dtype=np.uint8),
    )
    with Writer(path, version=9, storage_plugin=plugin) as w:
        m = w.add_connection("/map/cloud", codec.POINT_CLOUD2, typestore=ts)
        p = w.add_connection("/target/pose", codec.POSE_STAMPED, typestore=ts)
        w.write(m, 1_000_000_000, codec.encode_cloud(cloud, 1.0, "map"))
        for i in range(60):
            pose = StampedPose(1.0 + 0.1 * i, Pose.from_xyz_yaw(np.array([0.1 * i, 0.0, 0.0])))
            w.write(p, 1_000_000_000 + i * 100_000_000, codec.encode_pose(pose, "map"))
    if sealed and storage == "mcap":
        for f in path.glob("*.mcap"):
            add_mcap_checksums(f)
    return path


def _records(f: Path) -> list[tuple[int, int, int]]:
    """(opcode, offset, length) of every record of an MCAP file."""
    b, out, pos = f.read_bytes(), [], len(MCAP_MAGIC)
    while True:
        op, n = struct.unpack_from("<BQ", b, pos)
        out.append((op, pos, n))
        pos += 9 + n
        if op == 0x02:
            return out


def _damage(f: Path, offset: int, n: int, seed: int = 1) -> None:
    b = bytearray(f.read_bytes())
    b[offset : offset + n] = (
        np.random.default_rng(seed).integers(0, 256, n, dtype=np.uint8).tobytes()
    )
    f.write_bytes(bytes(b))


def test_checksums_are_added_and_the_bag_still_reads(tmp_path):
    bag = _write_bag(tmp_path / "bag")
    assert verify_bag(bag) == 3  # one chunk, the data section, the summary
    with Reader(bag) as r:
        assert sum(1 for _ in r.messages()) == 61


def test_4_kb_of_random_bytes_inside_a_chunk_are_found(tmp_path):
    # issue 12: this went unnoticed; replay and replay-plan exited 0 and published the damage
    bag = _write_bag(tmp_path / "bag")
    f = next(bag.glob("*.mcap"))
    op, off, n = next(r for r in _records(f) if r[0] == 0x06)
    assert n > 20_000
    _damage(f, off + 9 + 60 + 8_000, 4096)  # inside the chunk's records (the cloud's points)
    with pytest.raises(BagError, match="chunk CRC mismatch"):
        verify_bag(bag)


def test_damage_outside_chunks_breaks_the_data_section_or_summary_crc(tmp_path):
    bag = _write_bag(tmp_path / "bag")
    f = next(bag.glob("*.mcap"))
    recs = _records(f)
    _, off, n = next(r for r in recs if r[0] == 0x07)  # a message index, in the data section
    _damage(f, off + 9, min(n, 8))
    with pytest.raises(BagError, match="data section CRC mismatch"):
        verify_bag(bag)
    bag2 = _write_bag(tmp_path / "bag2")
    f2 = next(bag2.glob("*.mcap"))
    _, off, n = next(r for r in _records(f2) if r[0] == 0x04)  # a channel, in the summary
    _damage(f2, off + 9 + 4, 8)
    with pytest.raises(BagError, match="summary CRC mismatch"):
        verify_bag(bag2)


def test_truncated_and_unsealed_bags(tmp_path, caplog):
    bag = _write_bag(tmp_path / "bag")
    f = next(bag.glob("*.mcap"))
    f.write_bytes(f.read_bytes()[:-40])
    with pytest.raises(BagError, match="past the end|closing magic|truncated"):
        verify_bag(bag)
    plain = _write_bag(tmp_path / "plain", sealed=False)  # rosbags alone writes CRCs of 0
    assert verify_bag(plain) == 0
    from darhp.comms.bagcheck import check_bag

    check_bag(plain)
    assert "no MCAP checksums" in caplog.text


def test_sqlite3_integrity_is_checked(tmp_path):
    bag = _write_bag(tmp_path / "bag", storage="sqlite3")
    assert verify_bag(bag) == 1
    db = next(bag.glob("*.db3"))
    with sqlite3.connect(db) as con:
        page = con.execute("PRAGMA page_size").fetchone()[0]
    b = bytearray(db.read_bytes())
    b[page : page + 64] = bytes(range(64))  # the second page's header: a b-tree page no more
    db.write_bytes(bytes(b))
    with pytest.raises(BagError, match="sqlite3"):
        verify_bag(bag)


def test_replay_and_replay_plan_exit_non_zero_on_a_damaged_bag(tmp_path, caplog):
    from darhp.commands import replay
    from darhp.commands import replay_plan as plan_replay

    bag = _write_bag(tmp_path / "bag")
    f = next(bag.glob("*.mcap"))
    _, off, _ = next(r for r in _records(f) if r[0] == 0x06)
    _damage(f, off + 9 + 60 + 8_000, 4096)
    args = argparse.Namespace(
        bag=bag,
        remap=[],
        config=None,
        namespace=None,
        rate=1.0,
        start=0.0,
        loop=False,
        topics=None,
        restamp=False,
        no_progress=True,
        wait=0.0,
    )
    assert replay.main(args) == 1
    assert "chunk CRC mismatch" in caplog.text
    caplog.clear()
    pargs = argparse.Namespace(
        bag=bag,
        out=tmp_path / "plans",
        force=False,
        config=None,
        namespace=None,
        topic=[],
        rate_hz=5.0,
        start=0.0,
        duration=None,
        samples=21,
    )
    assert plan_replay.main(pargs) == 1
    assert "chunk CRC mismatch" in caplog.text
    assert not (tmp_path / "plans" / "plans.jsonl").exists()
