"""Config, map, route and profile files are read with a bound on the bytes actually read, not
on the size the file system reports: a /proc file reports 0 bytes and can be longer."""

from __future__ import annotations

from pathlib import Path

import pytest

import envs.config as config
from envs.config import ConfigError, read_text_file


def test_a_file_that_reports_zero_bytes_is_read_with_the_cap(monkeypatch) -> None:
    proc = Path("/proc/self/maps")  # st_size 0, content of several KiB
    assert proc.stat().st_size == 0 and len(proc.read_bytes()) > 64
    monkeypatch.setattr(config, "MAX_TEXT_FILE_BYTES", 64)
    with pytest.raises(ConfigError, match=r"config file '/proc/self/maps' is over 64 bytes"):
        read_text_file(proc, "config")


def test_a_file_within_the_cap_reads_whole(tmp_path: Path, monkeypatch) -> None:
    path = tmp_path / "c.json"
    path.write_text('{"traffic": {"setting_index": 3}}')
    monkeypatch.setattr(config, "MAX_TEXT_FILE_BYTES", len(path.read_bytes()))
    assert read_text_file(path, "config") == '{"traffic": {"setting_index": 3}}'
