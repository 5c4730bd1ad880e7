"""MAVLink2 signing keys: the key file both ends read, and the signing clock.

Key file (the GCS's `--signing-key FILE`, the SITL's `<params>.key`): the first line that is
not blank or a ``#`` comment is either 64 hex digits (the 32-byte secret itself) or a
passphrase, whose key is SHA-256 of its ASCII bytes, as MAVProxy's ``signing setup
PASSPHRASE`` and ``signing key PASSPHRASE`` derive it, so one passphrase serves MAVProxy and
this project alike. The file holds a secret: it must not be readable by group or others (as
ssh insists for its keys); a looser file is refused with the command to fix it.
"""
from __future__ import annotations

import hashlib
import stat
import time
from pathlib import Path

from rover_common.atomic import write_atomic

SIGNING_EPOCH_UNIX_S = 1420070400
"""MAVLink signing timestamps count 10 us units since 2015-01-01 00:00 UTC."""


class SigningKeyError(ValueError):
    """A key file is missing, unreadable, malformed or readable by others; says which."""


def passphrase_to_key(passphrase: str) -> bytes:
    """MAVProxy's derivation: SHA-256 of the passphrase's ASCII bytes."""
    try:
        raw = passphrase.encode("ascii")
    except UnicodeEncodeError:
        raise SigningKeyError("signing passphrase must be ASCII (MAVProxy hashes its ASCII "
                              "bytes)") from None
    return hashlib.sha256(raw).digest()


def parse_key_text(text: str) -> bytes:
    """The 32-byte key of a key file's text (hex key or passphrase)."""
    for line in text.splitlines():
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        if len(s) == 64:
            try:
                return bytes.fromhex(s)
            except ValueError:
                pass
        if any(c.isspace() for c in s):
            raise SigningKeyError("a signing passphrase may not contain spaces (MAVProxy takes "
                                  "one word)")
        return passphrase_to_key(s)
    raise SigningKeyError("no key in the signing key file (expected 64 hex digits or a "
                          "passphrase)")


def load_key(path: str | Path, check_mode: bool = True) -> bytes:
    """Read a key file; SigningKeyError names the file and the problem."""
    p = Path(path)
    try:
        st = p.stat()
        if not stat.S_ISREG(st.st_mode):
            raise SigningKeyError(f"{p}: signing key file is not a regular file")
        if check_mode and st.st_mode & 0o077:
            raise SigningKeyError(f"{p}: signing key file is readable by others "
                                  f"(mode {stat.S_IMODE(st.st_mode):o}); run: chmod 600 {p}")
        text = p.read_bytes().decode("utf-8")
    except SigningKeyError:
        raise
    except UnicodeDecodeError:
        raise SigningKeyError(f"{p}: signing key file is not UTF-8 text") from None
    except OSError as e:
        raise SigningKeyError(f"{p}: cannot read signing key file: {e.strerror or e}") from None
    try:
        return parse_key_text(text)
    except SigningKeyError as e:
        raise SigningKeyError(f"{p}: {e}") from None


def save_key(path: str | Path, key: bytes) -> None:
    """Write `key` as hex, mode 0600, atomically."""
    if len(key) != 32:
        raise ValueError("a MAVLink signing key is 32 bytes")
    write_atomic(path, "# MAVLink2 signing key (hex); keep private\n" + key.hex() + "\n", mode=0o600)


def signing_timestamp(now_unix_s: float | None = None) -> int:
    """The signing clock now (10 us units since 2015-01-01), as MAVProxy computes it."""
    now = time.time() if now_unix_s is None else now_unix_s
    return int((max(now, SIGNING_EPOCH_UNIX_S) - SIGNING_EPOCH_UNIX_S) * 1e5)


def harden_signature_check(mav) -> None:
    """Make a pymavlink codec compare the signature before it records the stream timestamp.

    pymavlink records a packet's timestamp for its (link, system, component) stream before it
    checks the signature, so one forged packet stamped far in the future would make every
    genuine packet of that stream "old". The reference C implementation checks the signature
    first; after this call the codec does too.
    """
    orig = type(mav).check_signature

    def check_signature(msgbuf, src_system, src_component):
        h = hashlib.sha256()
        h.update(mav.signing.secret_key)
        h.update(msgbuf[:-6])
        if h.digest()[:6] != bytes(msgbuf[-6:]):
            return False
        return orig(mav, msgbuf, src_system, src_component)

    mav.check_signature = check_signature
