"""Reviewer keys: Ed25519, private keys in PKCS#8 PEM (what ``openssl genpkey -algorithm
ed25519`` writes, so a reviewer may bring their own), public keys as 32 raw bytes in hex.

A private key here is unencrypted on disk and protected only by its 0600 mode: good for tests,
demos and a reviewer's own machine. Keys that guard real deployments belong in a hardware token
or an encrypted store; signing only needs ``sign_verdict`` to be given a key object.
"""

from __future__ import annotations

from pathlib import Path

from cryptography.exceptions import UnsupportedAlgorithm
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from ..errors import UserError
from .files import read_bytes, write_private

KEY_FIX = "give the reviewer's Ed25519 private key (PEM) written by 'python -m defoneos_mava.council keygen' or 'openssl genpkey -algorithm ed25519'"


def new_private_key() -> Ed25519PrivateKey:
    return Ed25519PrivateKey.generate()


def public_bytes(key: Ed25519PrivateKey) -> bytes:
    return key.public_key().public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)


def private_pem(key: Ed25519PrivateKey) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())


def write_private_key(path: str | Path, key: Ed25519PrivateKey) -> None:
    write_private(path, private_pem(key))


def load_private_key(path: str | Path) -> Ed25519PrivateKey:
    data = read_bytes(path, "private key", KEY_FIX)
    try:
        key = serialization.load_pem_private_key(data, password=None)
    except TypeError:
        raise UserError("private key is encrypted; this tool reads unencrypted PEM only", file=path, fix="decrypt it to a 0600 file, or sign with your own tool over the bytes in docs/council.md") from None
    except (ValueError, UnsupportedAlgorithm):
        raise UserError("not a PEM private key (a public key, a roster or another file?)", file=path, fix=KEY_FIX) from None
    if not isinstance(key, Ed25519PrivateKey):
        raise UserError(f"this is a {type(key).__name__.removeprefix('_')} key, not Ed25519", file=path, fix=KEY_FIX)
    return key
