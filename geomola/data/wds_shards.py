"""Where an export's shards are: a folder with index.json, a brace pattern or URLs webdataset opens,
resolved to the shard list of one split (with the index's per-shard sample counts)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

from geomola.data.wds_checks import check_all_shards, check_split_shards
from geomola.data.wds_codec import webdataset
from geomola.data.wds_export import INDEX_NAME, read_index
from geomola.errors import InputError

URL_SCHEMES = ("pipe", "http", "https", "s3", "gs", "ais", "hf", "file", "sftp", "scp", "ftps")


def is_webdataset_path(data: str) -> bool:
    """True when `data` names webdataset shards: an export folder, a .tar file, a brace pattern or a URL."""
    text = str(data)
    if urlparse(text).scheme in URL_SCHEMES or ("{" in text and ".." in text and "}" in text):
        return True
    path = Path(text)
    return (path / INDEX_NAME).is_file() or (path.suffix == ".tar" and path.is_file()) or path.name == INDEX_NAME


# --- where the shards are ----------------------------------------------------------------------


@dataclass
class ShardSource:
    """The shard URLs of one split, their sample counts when an index is known, and the export's metadata."""

    urls: list[str]
    counts: list[int] | None
    base: str
    index: dict[str, Any] | None
    index_url: str | None = None
    fields: dict[str, Any] | None = None  # the split's sample fields (dtype, shape) from the index, when recorded

    def beside(self, name: str) -> str:
        """Path or URL of file `name` in the export folder (next to index.json)."""
        if self.index_url is None:
            return _join(self.base, name)
        base, _, suffix = _split_url(self.index_url)
        return _join(base, name, suffix)

    @property
    def total(self) -> int | None:
        """Samples over all shards (None without an index)."""
        return None if self.counts is None else int(sum(self.counts))


def read_url_bytes(url: str) -> bytes | None:
    """Contents of a local path or a URL webdataset can open (pipe:, http, ...), or None when unreadable."""
    if urlparse(url).scheme in ("", "file"):
        path = Path(urlparse(url).path if url.startswith("file:") else url)
        return path.read_bytes() if path.is_file() else None
    try:
        with webdataset().gopen(url, "rb") as f:
            data = f.read()
        return data or None
    except Exception:  # noqa: BLE001 -- a missing remote file just means "not there"
        return None


def read_url_text(url: str) -> str | None:
    """`read_url_bytes` as text."""
    data = read_url_bytes(url)
    return None if data is None else data.decode()


def _split_url(url: str) -> tuple[str, str, str]:
    """(base, file name, suffix) of a shard URL: 'pipe:cat /d/x-{0..3}.tar -' -> ('pipe:cat /d', 'x-{0..3}.tar', ' -')."""
    base, tail = url.rsplit("/", 1) if "/" in url else ("", url)
    name, sep, rest = tail.partition(" ")
    return base, name, sep + rest


def _join(base: str, name: str, suffix: str = "") -> str:
    return (f"{base.rstrip('/')}/{name}" if base else name) + suffix


def _index_at(where: str, text: str) -> dict[str, Any]:
    """Parse an index.json text, with an error naming where it came from."""
    try:
        index = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(where, f"is not valid JSON ({exc})") from None
    if not isinstance(index, dict) or not isinstance(index.get("splits"), dict):
        raise InputError(where, "is not an index.json of `geomola export webdataset`")
    return index


def resolve_shards(data: str, split: str = "train", index: str | None = None) -> ShardSource:
    """The shards of `split` of an export, given as its folder, its index.json (path or URL), or a brace
    pattern / URL of shards (counts then come from the index.json beside them, or at `index`, if readable)."""
    text = str(data)
    if Path(text).is_dir():
        text = str(Path(text) / INDEX_NAME)
        if not Path(text).is_file():
            read_index(Path(data))  # raises the clear "not an export" error
    base, name, suffix = _split_url(text)
    if name == INDEX_NAME:
        raw = read_url_text(text)
        if raw is None:
            raise InputError(text, "cannot be read")
        idx = _index_at(text, raw)
        if split not in idx["splits"]:
            raise InputError(text, f"has no split {split!r} (it has {sorted(idx['splits'])})")
        shards = check_split_shards(idx, split, text)
        return ShardSource(
            [_join(base, name, suffix) for name, _ in shards],
            [n for _, n in shards],
            base,
            idx,
            text,
            _split_fields(idx, split),
        )
    urls = webdataset().shardlists.expand_urls(text)
    if not urls:
        raise InputError(text, "names no shards")
    index_url = index or _join(base, INDEX_NAME, suffix)
    raw = read_url_text(index_url)
    idx = None if raw is None else _index_at(index_url, raw)
    if idx is not None and split != "train":
        return resolve_shards(index_url, split)
    counts, fields = None, None
    if idx is not None:
        by_name = check_all_shards(idx, index_url)
        names = [_split_url(u)[1] for u in urls]
        if all(n in by_name for n in names):
            counts = [by_name[n] for n in names]
            splits = {n.rsplit("-", 1)[0] for n in names}  # checked index names: SPLIT-NNNNNN.tar
            fields = _split_fields(idx, splits.pop()) if len(splits) == 1 else None
    return ShardSource(urls, counts, base, idx, index_url if idx is not None else None, fields)


def _split_fields(index: dict[str, Any], split: str) -> dict[str, Any] | None:
    """The sample fields the index records for `split` (None for exports made before they were recorded)."""
    entry = index["splits"].get(split)
    return entry.get("fields") if isinstance(entry, dict) else None
