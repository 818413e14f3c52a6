"""Where a dataset is stored: a local folder or any filesystem pyarrow supports.

`Storage("out/ds")` is a local folder; `Storage("s3://bucket/ds")`, `Storage("gs://...")`
or any URI `pyarrow.fs.FileSystem.from_uri` understands is remote, and so is an explicit
`pyarrow.fs.FileSystem` (e.g. an fsspec filesystem wrapped in `PyFileSystem(FSSpecHandler(...))`).
Every write goes to a temporary name first and is then moved into place, so a reader never
sees a half-written file under its final name.
"""

from __future__ import annotations

import hashlib
import json
import uuid
from pathlib import Path

import pyarrow.fs as pafs

from falldata.dataset.layout import TEMP_SUFFIX, atomic_write_bytes
from falldata.errors import FalldataError


class Storage:
    def __init__(self, location: str | Path, filesystem: pafs.FileSystem | None = None):
        text = str(location)
        if filesystem is not None:
            self.fs, self.root = filesystem, text.rstrip("/")
        elif "://" in text and not text.startswith("file://"):
            try:
                self.fs, self.root = pafs.FileSystem.from_uri(text)
            except (pafs.ArrowInvalid if hasattr(pafs, "ArrowInvalid") else Exception, ValueError, OSError) as exc:
                raise FalldataError(f"cannot open {text}: {exc}") from None
        else:
            self.fs = pafs.LocalFileSystem()
            self.root = str(Path(text.removeprefix("file://")).absolute())
        self.local = isinstance(self.fs, pafs.LocalFileSystem)
        self.display = text

    def path(self, relative: str) -> str:
        return f"{self.root}/{relative}" if relative else self.root

    def local_path(self, relative: str = "") -> Path:
        if not self.local:
            raise FalldataError(f"{self.display} is not a local folder")
        return Path(self.path(relative))

    def exists(self, relative: str) -> bool:
        return self.fs.get_file_info(self.path(relative)).type != pafs.FileType.NotFound

    def is_empty_or_missing(self) -> bool:
        info = self.fs.get_file_info(self.root)
        if info.type == pafs.FileType.NotFound:
            return True
        if info.type != pafs.FileType.Directory:
            raise FalldataError(f"{self.display} exists and is not a directory")
        return not self.fs.get_file_info(pafs.FileSelector(self.root, recursive=False))

    def read_bytes(self, relative: str) -> bytes:
        with self.fs.open_input_stream(self.path(relative)) as stream:
            return stream.read()

    def sha256(self, relative: str, block_size: int = 1 << 20) -> str:
        """Hex SHA-256 of a stored file, read in blocks (FileNotFoundError if it is missing)."""
        digest = hashlib.sha256()
        with self.fs.open_input_stream(self.path(relative)) as stream:
            while block := stream.read(block_size):
                digest.update(block)
        return digest.hexdigest()

    def write_atomic(self, relative: str, payload: bytes) -> None:
        if self.local:
            atomic_write_bytes(Path(self.path(relative)), payload)
            return
        final = self.path(relative)
        self.fs.create_dir(final.rsplit("/", 1)[0], recursive=True)
        temp = f"{final}.{uuid.uuid4().hex[:8]}{TEMP_SUFFIX}"
        try:
            with self.fs.open_output_stream(temp) as stream:
                stream.write(payload)
            self.fs.move(temp, final)
        except BaseException:
            self._delete_quietly(temp)
            raise

    def write_json(self, relative: str, payload: dict) -> None:
        self.write_atomic(relative, (json.dumps(payload, indent=2) + "\n").encode())

    def delete(self, relative: str) -> None:
        self._delete_quietly(self.path(relative))

    def _delete_quietly(self, full_path: str) -> None:
        try:
            self.fs.delete_file(full_path)
        except (FileNotFoundError, OSError):
            pass

    def remove_temp_files(self) -> int:
        if self.fs.get_file_info(self.root).type == pafs.FileType.NotFound:
            return 0
        infos = self.fs.get_file_info(pafs.FileSelector(self.root, recursive=True))
        temps = [i.path for i in infos if i.type == pafs.FileType.File and i.path.endswith(TEMP_SUFFIX)]
        for temp in temps:
            self._delete_quietly(temp)
        return len(temps)

    def check_writable(self) -> None:
        probe = f".falldata-write-probe-{uuid.uuid4().hex[:8]}"
        try:
            self.fs.create_dir(self.root, recursive=True)
            with self.fs.open_output_stream(self.path(probe)) as stream:
                stream.write(b"x" * 4096)
            self.fs.delete_file(self.path(probe))
        except OSError as exc:
            raise FalldataError(f"output directory {self.display} is not writable: {exc.strerror or exc}") from None
