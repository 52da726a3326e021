"""The RFC 9162 (Certificate Transparency v2) Merkle tree over the log's records, and its proofs.

Hashes are SHA-256 with domain separation, so a leaf can never pass for an inner node:

    leaf  = SHA-256(0x00 || entry)
    node  = SHA-256(0x01 || left || right)
    MTH({}) = SHA-256("")

A tree of n > 1 leaves splits at k, the largest power of two below n: the left part is a perfect
tree of k leaves, the right part holds the rest. The shape is therefore fixed by n alone, which is
what makes two proofs useful:

- an inclusion proof (section 2.1.3) shows one entry is in a tree of a given root;
- a consistency proof (section 2.1.4) shows a tree of size m is a prefix of a tree of size n >= m,
  given only the two roots. A verifier holding an older trusted root uses it to tell an honest,
  longer log from a forked or rolled-back one without re-reading old entries.

Functions take lists of leaf hashes (not entries) so callers hash each entry once. The proof
builders follow the RFC's recursive definitions (PATH, PROOF/SUBPROOF); the verifiers follow its
iterative algorithms step by step, because those are what other implementations check against.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence

HASH_SIZE = 32
EMPTY_ROOT = hashlib.sha256(b"").digest()


def leaf_hash(entry: bytes) -> bytes:
    return hashlib.sha256(b"\x00" + entry).digest()


def node_hash(left: bytes, right: bytes) -> bytes:
    return hashlib.sha256(b"\x01" + left + right).digest()


def split_point(n: int) -> int:
    """The largest power of two strictly below ``n`` (n >= 2): where RFC 9162 splits a tree."""
    return 1 << ((n - 1).bit_length() - 1)


def root_hash(leaf_hashes: Sequence[bytes]) -> bytes:
    """MTH over the leaves, by the RFC's recursive definition."""
    return _subtree_hash(leaf_hashes, 0, len(leaf_hashes))


def tree_hash(entries: Sequence[bytes]) -> bytes:
    """MTH over raw entries (hashes each as a leaf first)."""
    return root_hash([leaf_hash(e) for e in entries])


def _subtree_hash(leaves: Sequence[bytes], lo: int, hi: int) -> bytes:
    n = hi - lo
    if n == 0:
        return EMPTY_ROOT
    if n == 1:
        return leaves[lo]
    k = split_point(n)
    return node_hash(_subtree_hash(leaves, lo, lo + k), _subtree_hash(leaves, lo + k, hi))


def inclusion_proof(leaf_hashes: Sequence[bytes], index: int) -> list[bytes]:
    """PATH(index, D[n]): the sibling hashes from the leaf up to the root."""
    if not 0 <= index < len(leaf_hashes):
        raise ValueError(f"leaf {index} is not in a tree of {len(leaf_hashes)}")
    return _path(leaf_hashes, index, 0, len(leaf_hashes))


def _path(leaves: Sequence[bytes], m: int, lo: int, hi: int) -> list[bytes]:
    n = hi - lo
    if n == 1:
        return []
    k = split_point(n)
    if m < k:
        return _path(leaves, m, lo, lo + k) + [_subtree_hash(leaves, lo + k, hi)]
    return _path(leaves, m - k, lo + k, hi) + [_subtree_hash(leaves, lo, lo + k)]


def consistency_proof(leaf_hashes: Sequence[bytes], old_size: int) -> list[bytes]:
    """PROOF(old_size, D[n]): what links the root of the first ``old_size`` leaves to the whole tree.

    Empty when old_size is 0 or n (nothing to prove: any tree extends the empty one, and a tree
    is consistent with itself exactly when the roots agree).
    """
    n = len(leaf_hashes)
    if not 0 <= old_size <= n:
        raise ValueError(f"no consistency proof from size {old_size} to size {n}")
    if old_size in (0, n):
        return []
    return _subproof(leaf_hashes, old_size, 0, n, True)


def _subproof(leaves: Sequence[bytes], m: int, lo: int, hi: int, whole_old_tree: bool) -> list[bytes]:
    n = hi - lo
    if m == n:
        # The old tree is this very subtree: the verifier already has its root when it is the whole
        # old tree; otherwise it must be told.
        return [] if whole_old_tree else [_subtree_hash(leaves, lo, hi)]
    k = split_point(n)
    if m <= k:
        return _subproof(leaves, m, lo, lo + k, whole_old_tree) + [_subtree_hash(leaves, lo + k, hi)]
    return _subproof(leaves, m - k, lo + k, hi, False) + [_subtree_hash(leaves, lo, lo + k)]


def verify_inclusion(index: int, tree_size: int, leaf: bytes, proof: Sequence[bytes], root: bytes) -> bool:
    """RFC 9162 section 2.1.3.2: does ``proof`` place ``leaf`` at ``index`` in the tree of ``root``?"""
    if index < 0 or index >= tree_size or not _all_hashes(proof, leaf, root):
        return False
    fn, sn = index, tree_size - 1
    r = leaf
    for p in proof:
        if sn == 0:
            return False
        if fn & 1 or fn == sn:
            r = node_hash(p, r)
            if not fn & 1:
                while fn and not fn & 1:
                    fn >>= 1
                    sn >>= 1
        else:
            r = node_hash(r, p)
        fn >>= 1
        sn >>= 1
    return sn == 0 and r == root


def verify_consistency(
    old_size: int, new_size: int, old_root: bytes, new_root: bytes, proof: Sequence[bytes]
) -> bool:
    """RFC 9162 section 2.1.4.2: is the tree of ``old_root`` a prefix of the tree of ``new_root``?"""
    if old_size < 0 or new_size < old_size or not _all_hashes(proof, old_root, new_root):
        return False
    if old_size == new_size:
        return not proof and old_root == new_root
    if old_size == 0:
        return not proof  # every tree extends the empty tree
    if not proof:
        return False
    path = list(proof)
    if old_size & (old_size - 1) == 0:  # a perfect old tree is itself a node of the new one
        path.insert(0, old_root)
    fn, sn = old_size - 1, new_size - 1
    while fn & 1:
        fn >>= 1
        sn >>= 1
    fr = sr = path[0]
    for c in path[1:]:
        if sn == 0:
            return False
        if fn & 1 or fn == sn:
            fr = node_hash(c, fr)
            sr = node_hash(c, sr)
            if not fn & 1:
                while fn and not fn & 1:
                    fn >>= 1
                    sn >>= 1
        else:
            sr = node_hash(sr, c)
        fn >>= 1
        sn >>= 1
    return fr == old_root and sr == new_root and sn == 0


def _all_hashes(proof: Sequence[bytes], *hashes: bytes) -> bool:
    return all(isinstance(h, bytes) and len(h) == HASH_SIZE for h in (*proof, *hashes))


class MerkleAccumulator:
    """The tree's right edge: one perfect-subtree root per set bit of the size (a "compact range").

    Appending is O(1) amortised and the root O(log n), so the writer can sign a checkpoint after
    every record without rehashing the log. The root folds the subtrees from the right, which is
    exactly the RFC's split (largest power of two first).
    """

    def __init__(self) -> None:
        self._size = 0
        self._peaks: list[bytes] = []  # roots of perfect subtrees, largest first

    @property
    def size(self) -> int:
        return self._size

    def append(self, leaf: bytes) -> None:
        node = leaf
        size = self._size
        while size & 1:  # merge equal-sized neighbours, like carrying in binary addition
            node = node_hash(self._peaks.pop(), node)
            size >>= 1
        self._peaks.append(node)
        self._size += 1

    def root(self) -> bytes:
        if not self._peaks:
            return EMPTY_ROOT
        acc = self._peaks[-1]
        for peak in reversed(self._peaks[:-1]):
            acc = node_hash(peak, acc)
        return acc
