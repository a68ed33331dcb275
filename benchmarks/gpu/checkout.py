"""A small copy of the checkout for a GPU machine without LIBERO, and the step that keeps test data out of it.

    python benchmarks/gpu/checkout.py size      # what the copy holds: tree (slimmed) + kit, of 64 MiB
    python benchmarks/gpu/checkout.py slim      # before copying: hide HIDDEN from the checkout
    python benchmarks/gpu/checkout.py restore   # after it, whatever happened: every tracked file back

The copy is what ``rsync`` or ``scp`` of the checkout sends: its tracked files and its untracked
files that git does not ignore (and a ``shared/`` folder inside it), plus ``gpu-kit/``; the kit
is sized so that the two stay within 64 MiB (``COPY_LIMIT``). The check never reads ``HIDDEN``:
the test suite with its golden fixtures (37 MiB today, growing with every model kind) and the
docs. ``slim`` hides them with git's sparse-checkout (non-cone patterns, this worktree only:
``git sparse-checkout set --no-cone``); git keeps every file in its object store, so nothing can
be lost, and ``restore`` (``git sparse-checkout disable``) brings every tracked file back.
``restore`` is idempotent and works from any state ``slim`` may have left, an interrupted one
included.

The copy's size is counted from the files themselves; ``size`` counts the tree as ``slim``
would leave it (``copied_bytes(hidden=HIDDEN)``), so the size test in
``tests/test_gpu_check.py`` never counts a fixture.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
MIB = 2**20
COPY_LIMIT = 64 * MIB  # the slimmed tree plus the kit
#: Folders the check never reads, hidden from the copy by ``slim``.
HIDDEN = ("tests/", "docs/")
KIT = ROOT / "gpu-kit"
#: The manifest of the last full kit, committed: what the size test adds to the tree.
KIT_RECORD = ROOT / "benchmarks" / "gpu" / "kit.json"


class CheckoutError(RuntimeError):
    """The checkout cannot be slimmed or restored as asked (message: what to do)."""


def git(*args: str, root: Path = ROOT) -> str:
    done = subprocess.run(["git", *args], cwd=root, capture_output=True, text=True)
    if done.returncode != 0:
        raise CheckoutError(f"git {' '.join(args)} failed in {root}: {done.stderr.strip()}")
    return done.stdout


def listed(root: Path = ROOT) -> list[str]:
    """Paths the copy considers: tracked, and untracked but not ignored (relative, '/'-separated)."""
    out = git("ls-files", "-z", "--cached", "--others", "--exclude-standard", root=root)
    return sorted({p for p in out.split("\0") if p})


def copied_files(root: Path = ROOT, hidden: tuple[str, ...] = ()) -> list[Path]:
    """The files the copy holds, with ``hidden`` (folder prefixes) left out as ``slim`` leaves them.

    A tracked file absent from the working tree (hidden by a sparse checkout) is not copied;
    a symbolic link travels as a link (its own size). ``shared/`` inside the checkout travels whole.
    """
    files = [root / p for p in listed(root) if not p.startswith(hidden)]
    shared = root / "shared"
    if shared.is_dir():
        files += [f for f in shared.rglob("*") if f.is_file() or f.is_symlink()]
    return sorted({f for f in files if f.is_symlink() or f.is_file()})


def copied_bytes(root: Path = ROOT, hidden: tuple[str, ...] = ()) -> int:
    return sum(f.lstat().st_size for f in copied_files(root, hidden))


def folder_bytes(folder: Path) -> int:
    """Bytes under a carried folder (0 when it does not exist)."""
    return sum(f.lstat().st_size for f in folder.rglob("*") if f.is_file() or f.is_symlink()) if folder.exists() else 0


def is_slim(root: Path = ROOT) -> bool:
    """Whether this worktree is a sparse checkout (``slim`` left it so)."""
    done = subprocess.run(["git", "config", "--get", "--bool", "core.sparseCheckout"], cwd=root, capture_output=True,
                          text=True)
    return done.stdout.strip() == "true"


def slim(root: Path = ROOT, kit: Path = KIT) -> int:
    """Hide ``HIDDEN`` from the working tree; returns the bytes of the copy with ``kit``.

    Refuses (nothing changed) when a hidden folder holds changes or untracked files, which
    would travel or be mixed with the restored files, and restores when the copy would still
    exceed 64 MiB.
    """
    if git("rev-parse", "--show-toplevel", root=root).strip() != str(root.resolve()):
        raise CheckoutError(f"{root} is not the root of a git checkout")
    dirty = git("status", "--porcelain", "--untracked-files=all", "--", *HIDDEN, root=root).strip()
    if dirty:
        first = dirty.splitlines()[0]
        raise CheckoutError(f"{', '.join(HIDDEN)} hold uncommitted changes or untracked files ({first!r}, ...); "
                            "commit or stash them, then slim again")
    git("sparse-checkout", "set", "--no-cone", "/*", *(f"!/{h}" for h in HIDDEN), root=root)
    # Ignored files (__pycache__) may stay behind: they never travel.
    left = [p for p in git("ls-files", "-z", "--", *HIDDEN, root=root).split("\0") if p and os.path.lexists(root / p)]
    total = copied_bytes(root) + folder_bytes(kit)
    if left or total > COPY_LIMIT:
        restore(root)
        why = f"{left[0]} is still there" if left else f"the copy would be {total / MIB:.1f} MiB, over 64 MiB"
        raise CheckoutError(f"slimming did not make the copy fit ({why}); the checkout is restored")
    return total


def restore(root: Path = ROOT) -> None:
    """Every tracked file back in the working tree, from whatever state ``slim`` left."""
    git("sparse-checkout", "disable", root=root)
    missing = [p for p in git("ls-files", "-z", root=root).split("\0") if p and not os.path.lexists(root / p)]
    if missing:  # deleted by hand, not by slim: git can still bring them back
        raise CheckoutError(f"{len(missing)} tracked files are missing after restoring, e.g. {missing[0]}; "
                            f"git checkout -- {missing[0]} brings one back")


def report(root: Path = ROOT, kit: Path = KIT) -> dict:
    """Sizes in MiB: the tree as it is, the tree slimmed, the kit, and the copy (slimmed tree + kit)."""
    tree, slimmed, kit_bytes = copied_bytes(root), copied_bytes(root, HIDDEN), folder_bytes(kit)
    return {"tree_mib": round(tree / MIB, 2), "slim_tree_mib": round(slimmed / MIB, 2),
            "kit_mib": round(kit_bytes / MIB, 2), "copy_mib": round((slimmed + kit_bytes) / MIB, 2),
            "limit_mib": COPY_LIMIT // MIB, "slim": is_slim(root)}


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if args not in (["size"], ["slim"], ["restore"]):
        print("usage: checkout.py size|slim|restore", file=sys.stderr)
        return 2
    try:
        if args == ["slim"]:
            total = slim()
            print(f"slim: {', '.join(HIDDEN)} hidden; the copy with gpu-kit is {total / MIB:.1f} of "
                  f"64 MiB. After copying: python benchmarks/gpu/checkout.py restore")
        elif args == ["restore"]:
            restore()
            print("restored: every tracked file is in the working tree")
        else:
            print(json.dumps(report(), indent=2))
    except CheckoutError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
