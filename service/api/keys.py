"""Keys that callers present: read from a setting (a comma list, or ``@/path`` with one key per line, as a mounted
Kubernetes Secret is), and matched in constant time. A key is never logged nor put in an error message."""

from __future__ import annotations

import hmac
from pathlib import Path

from pydantic import SecretStr


class KeyConfigError(ValueError):
    """A key setting that cannot be used; the message names the setting (and the file), never a key."""


class KeyRing:
    """A set of keys; ``matches`` takes as long whichever key (if any) the presented one equals."""

    def __init__(self, keys: tuple[bytes, ...]) -> None:
        self._keys = keys

    def __bool__(self) -> bool:
        return bool(self._keys)

    def matches(self, presented: bytes) -> bool:
        # Bytes, not str: compare_digest refuses non-ASCII text, and a client's header may hold any byte.
        # Every key is compared, so the time does not say which one matched.
        matched = False
        for key in self._keys:
            matched |= hmac.compare_digest(key, presented)
        return matched


def load_keys(setting: str, value: SecretStr | None) -> KeyRing:
    """The keys of ``setting`` (e.g. ``ARAS_API_KEYS``); none when unset. Set but holding no key is an error, so
    that an empty Secret cannot leave the service open without anyone noticing."""
    if value is None:
        return KeyRing(())
    text = value.get_secret_value()
    if text.startswith("@"):
        path = Path(text[1:])
        try:
            keys = path.read_text(encoding="utf-8").splitlines()
        except (OSError, UnicodeDecodeError) as error:
            raise KeyConfigError(f"{setting}: cannot read the key file {path}: {error.__class__.__name__}") from None
        where = f"the key file {path}"
    else:
        keys, where = text.split(","), "the list"
    ring = tuple(dict.fromkeys(key.strip().encode() for key in keys if key.strip()))
    if not ring:
        raise KeyConfigError(f"{setting} is set but {where} holds no key; unset it to run without keys")
    return KeyRing(ring)
