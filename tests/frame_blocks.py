"""The shared-memory frame blocks a process maps (Linux ``/proc``): a block whose name is gone from
/dev/shm cannot outlive the processes that map it, whatever kills them."""

from __future__ import annotations

from pathlib import Path

SHM = Path("/dev/shm")


def mapped_frame_blocks(pid: int) -> dict[str, bool]:
    """Each POSIX shared-memory block (``psm_*``) that process ``pid`` maps, and whether its name is still in /dev/shm."""
    blocks = {}
    for line in Path(f"/proc/{pid}/maps").read_text().splitlines():
        fields = line.split(maxsplit=5)
        if len(fields) == 6 and fields[5].startswith(f"{SHM}/psm_"):
            path = fields[5]
            blocks[Path(path.removesuffix(" (deleted)")).name] = not path.endswith(" (deleted)")
    return blocks


def left_in_dev_shm(names) -> list[str]:
    return [n for n in names if (SHM / n).exists()]
