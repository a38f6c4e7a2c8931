"""Decode errors of damaged MCAPs (lz4 RuntimeError, UnicodeDecodeError, CRC mismatch, a chunk that does not match
its index) are one DataError line naming the file, exit code 2 at the command line."""
from __future__ import annotations

import io
import shutil

import pytest
from click.testing import CliRunner
from mcap.reader import make_reader

from langocc.cli.main import cli
from langocc.errors import DataError
from langocc.pipeline.mcap_reader import open_scene


def _read_all(path) -> int:
    with open_scene(str(path)) as scene:
        return sum(1 for _ in scene.keyframes())


def _copy(tiny_mcap_dir, tmp_path):
    """A copy of the MCAP folder and the path of its first scene file."""
    out = tmp_path / "mcap"
    shutil.copytree(tiny_mcap_dir, out)
    return out, sorted(out.glob("*.mcap"))[0]


def _summary(blob: bytes):
    return make_reader(io.BytesIO(blob)).get_summary()


def _lz4_damaged(path) -> None:
    """Overwrite the LZ4 frame magic of the first lz4 chunk (the chunk's framing and CRC stay as written)."""
    blob = bytearray(path.read_bytes())
    ci = next(c for c in _summary(bytes(blob)).chunk_indexes if c.compression == "lz4")
    start = ci.chunk_start_offset + ci.chunk_length - ci.compressed_size
    blob[start:start + 4] = b"\0\0\0\0"
    path.write_bytes(bytes(blob))


def test_lz4_error_is_a_data_error(tiny_mcap_dir, tmp_path):
    _, path = _copy(tiny_mcap_dir, tmp_path)
    _lz4_damaged(path)
    with open(path, "rb") as f, pytest.raises(RuntimeError):  # what the mcap reader raises
        list(make_reader(f, validate_crcs=True).iter_messages())
    with pytest.raises(DataError, match=f"unreadable MCAP {path}: RuntimeError"):
        _read_all(path)


def test_invalid_utf8_is_a_data_error(tiny_mcap_dir, tmp_path):
    _, path = _copy(tiny_mcap_dir, tmp_path)
    blob = bytearray(path.read_bytes())
    mi = next(m for m in _summary(bytes(blob)).metadata_indexes if m.name == "scene")
    at = bytes(blob).index(b"synthetic-town", mi.offset, mi.offset + mi.length)
    blob[at] = 0xFF  # 0xFF is not UTF-8: the location value does not decode
    path.write_bytes(bytes(blob))
    with open(path, "rb") as f, pytest.raises(UnicodeDecodeError):
        list(make_reader(f).iter_metadata())
    with pytest.raises(DataError, match=f"unreadable MCAP {path}: UnicodeDecodeError"):
        _read_all(path)


def test_crc_mismatch_and_bad_framing_are_data_errors(tiny_mcap_dir, tmp_path):
    _, path = _copy(tiny_mcap_dir, tmp_path)
    good = path.read_bytes()
    ci = next(c for c in _summary(good).chunk_indexes if c.compression == "")
    bad = bytearray(good)
    bad[ci.chunk_start_offset + ci.chunk_length - 3] ^= 0x01  # message data of an uncompressed chunk
    path.write_bytes(bytes(bad))
    with pytest.raises(DataError, match=f"unreadable MCAP {path}: CRCValidationError"):
        _read_all(path)
    bad = bytearray(good)
    bad[ci.chunk_start_offset + 9 + 24 + 4 + 4 + 8 - 1] ^= 0x10  # top byte of the chunk's records length
    path.write_bytes(bytes(bad))
    with pytest.raises(DataError, match=f"corrupt MCAP {path}: chunk at offset {ci.chunk_start_offset} does not match its index"):
        _read_all(path)
    bad = bytearray(good)
    bad[len(good) - 8 - 10] ^= 0x01  # the footer's summary_offset_start
    path.write_bytes(bytes(bad))
    with pytest.raises(DataError, match=f"corrupt MCAP {path}: summary CRC mismatch"):
        _read_all(path)


def test_damaged_mcap_exits_2_with_one_line(tiny_mcap_dir, tmp_path):
    mcap_dir, path = _copy(tiny_mcap_dir, tmp_path)
    _lz4_damaged(path)
    result = CliRunner().invoke(cli, ["extract-features", "--mcap", str(mcap_dir), "--out", str(tmp_path / "cache"),
                                      "--image-size", "64x112", "--stride", "8"])
    assert result.exit_code == 2, (result.output, result.exception)
    errors = [line for line in result.output.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and str(path) in errors[0] and "Traceback" not in result.output


def _bare_file(path, schema: str, crcs: bool) -> None:
    """An MCAP with only the scene and keyframes metadata (no keyframes), by the official writer."""
    from mcap.writer import Writer

    with open(path, "wb") as f:
        w = Writer(f, enable_crcs=crcs)
        w.start()
        meta = {"schema": schema, "scene_token": "s", "scene_name": "n", "log_token": "l", "location": "x",
                "description": "", "split": "train", "n_keyframes": "0", "dataroot_version": "v1.0-x"}
        w.add_metadata("scene", meta)
        w.add_metadata("keyframes", {"json": "[]"})
        w.finish()


def test_files_without_crcs_read_only_for_layouts_without_them(tmp_path):
    """v1 / v2 files carry no CRCs and still read; a v3 file without them is corrupt."""
    path = tmp_path / "x.mcap"
    _bare_file(path, "mcap_topics.v2", crcs=False)
    with open_scene(str(path)) as scene:
        assert scene.info.scene_name == "n" and list(scene.keyframes()) == []
    _bare_file(path, "mcap_topics.v3", crcs=False)
    with pytest.raises(DataError, match=f"corrupt MCAP {path}: layout mcap_topics.v3 but no summary CRC"):
        open_scene(str(path))
    _bare_file(path, "mcap_topics.v3", crcs=True)  # the official writer's summary CRC, but unsigned metadata
    with pytest.raises(DataError, match="but metadata record 'scene' has no crc32"):
        open_scene(str(path))
