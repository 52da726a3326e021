"""Ed25519 signing keys for the audit log: generate, store, load, and name them.

A key is named by its key id: the SHA-256 of the raw 32-byte public key, in hex. The verifier
always recomputes it from key bytes, never trusts a declared id.

Files: the private key as unencrypted PKCS#8 PEM, mode 0600, written atomically (temporary file,
fsync, rename) so a crash never leaves half a key; the public key as SubjectPublicKeyInfo PEM.
"""

from __future__ import annotations

import dataclasses
import hashlib
import stat
from pathlib import Path

from cryptography.exceptions import UnsupportedAlgorithm
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

from ..errors import UserError
from ..fileio import atomic_write

PRIVATE_KEY_FILE = "audit_ed25519"
PUBLIC_KEY_FILE = "audit_ed25519.pub"


@dataclasses.dataclass(frozen=True)
class KeyFiles:
    private_key: Path
    public_key: Path
    key_id: str


def raw_public_key(public_key: Ed25519PublicKey) -> bytes:
    return public_key.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)


def key_id(public_key: Ed25519PublicKey | bytes) -> str:
    """SHA-256 of the raw public key, hex: the one name a key goes by."""
    raw = public_key if isinstance(public_key, bytes) else raw_public_key(public_key)
    return hashlib.sha256(raw).hexdigest()


def public_key_from_raw(raw: bytes) -> Ed25519PublicKey:
    return Ed25519PublicKey.from_public_bytes(raw)


def generate_key_files(out_dir: str | Path, *, overwrite: bool = False) -> KeyFiles:
    """A fresh key pair in ``out_dir``; refuses to replace an existing key unless ``overwrite``."""
    out = Path(out_dir)
    private_path, public_path = out / PRIVATE_KEY_FILE, out / PUBLIC_KEY_FILE
    if not overwrite:
        for path in (private_path, public_path):
            if path.exists():
                raise UserError(
                    "a key already exists here; replacing it would orphan every log it signed",
                    file=path,
                    fix="choose another --out folder, or pass --force if you really mean to replace it",
                )
    if out.exists() and not out.is_dir():
        raise UserError("is not a folder", file=out, fix="pass a folder for --out")
    out.mkdir(parents=True, exist_ok=True)
    key = Ed25519PrivateKey.generate()
    private_pem = key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )
    public_pem = key.public_key().public_bytes(
        serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo
    )
    atomic_write(private_path, private_pem, mode=0o600)
    atomic_write(public_path, public_pem, mode=0o644)
    return KeyFiles(private_path, public_path, key_id(key.public_key()))


def load_signing_key(path: str | Path) -> Ed25519PrivateKey:
    """The private key at ``path``; refuses one that others can read, as ssh does."""
    path = Path(path)
    data = _read_key_file(path, "private key")
    mode = path.stat().st_mode
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise UserError(
            f"private key is readable by other users (mode {stat.S_IMODE(mode):o})",
            file=path,
            fix=f"chmod 600 {path}",
        )
    if b"PUBLIC KEY" in data and b"PRIVATE KEY" not in data:
        raise UserError("this is a public key; signing needs the private key", file=path,
                        fix=f"pass the file without .pub (keygen writes {PRIVATE_KEY_FILE})")
    try:
        key = serialization.load_pem_private_key(data, password=None)
    except TypeError:
        raise UserError("private key is encrypted; the audit writer needs an unencrypted key", file=path,
                        fix="write one with `python -m defoneos_mava.audit keygen --out DIR`") from None
    except (ValueError, UnsupportedAlgorithm) as err:
        raise UserError(f"not a PEM private key ({err})", file=path,
                        fix="write one with `python -m defoneos_mava.audit keygen --out DIR`") from None
    if not isinstance(key, Ed25519PrivateKey):
        raise UserError(f"is a {type(key).__name__}, not an Ed25519 key", file=path,
                        fix="write one with `python -m defoneos_mava.audit keygen --out DIR`")
    return key


def load_public_key(path: str | Path) -> Ed25519PublicKey:
    path = Path(path)
    data = _read_key_file(path, "public key")
    if b"PRIVATE KEY" in data:
        raise UserError("this is a private key; pinning a verifier needs only the public key", file=path,
                        fix=f"pass the .pub file (keygen writes {PUBLIC_KEY_FILE}); keep the private key off verifiers")
    try:
        key = serialization.load_pem_public_key(data)
    except (ValueError, UnsupportedAlgorithm) as err:
        raise UserError(f"not a PEM public key ({err})", file=path,
                        fix=f"pass the {PUBLIC_KEY_FILE} file that keygen wrote") from None
    if not isinstance(key, Ed25519PublicKey):
        raise UserError(f"is a {type(key).__name__}, not an Ed25519 key", file=path,
                        fix=f"pass the {PUBLIC_KEY_FILE} file that keygen wrote")
    return key


def _read_key_file(path: Path, what: str) -> bytes:
    if not path.exists():
        raise UserError(f"{what} file not found", file=path,
                        fix="check the path, or create a key with `python -m defoneos_mava.audit keygen --out DIR`")
    if not path.is_file():
        raise UserError(f"{what} path is not a file", file=path, fix=f"pass the {what} file itself")
    return path.read_bytes()
