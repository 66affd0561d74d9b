"""Strip the symbol tables and debug sections of the shared objects under DIR (the images'
build stages: docker/slim-venv.sh), keeping only the strips that change nothing the loader
maps.

    python3 docker/strip.py DIR...

Every ELF file named ``*.so`` or ``*.so.N...`` is stripped (``strip --strip-unneeded``, binutils)
into a copy, and the copy replaces it only if it loads exactly the same memory image: the same
program headers (offsets in the file aside), every loaded segment's bytes identical, and
every segment's file offset congruent to its address modulo the page size. The last check is
the one that fails: binutils' strip rewrites files that patchelf has edited (auditwheel's
grafted libraries, ``numpy.libs/``, and the extensions whose RPATH it set) with misaligned
segments, which the loader refuses ("ELF load command address/offset not page-aligned"); such
files are kept as they are. What a strip removes (``.symtab``, ``.strtab``, ``.debug_*``) is
read by debuggers and profilers, never by the loader: ``.dynsym``, which it links with, stays.
Standard library only (it runs on the bare base image, with binutils installed).
"""

from __future__ import annotations

import os
import shutil
import struct
import subprocess
import sys

PAGE = 4096
PT_LOAD = 1
CHUNK = 1 << 20


def is_shared_object(path: str) -> bool:
    name = os.path.basename(path)
    if not (name.endswith(".so") or ".so." in name) or os.path.islink(path):
        return False
    if not os.path.isfile(path):
        return False
    with open(path, "rb") as f:
        return f.read(4) == b"\x7fELF"


def program_headers(path: str) -> list[tuple[int, ...]]:
    """(p_type, p_flags, p_offset, p_vaddr, p_paddr, p_filesz, p_memsz, p_align) of a 64-bit
    little-endian ELF file; [] for any other class or byte order (left unstripped)."""
    with open(path, "rb") as f:
        head = f.read(64)
        if len(head) < 64 or head[4] != 2 or head[5] != 1:
            return []
        (phoff,) = struct.unpack_from("<Q", head, 32)
        phentsize, phnum = struct.unpack_from("<HH", head, 54)
        f.seek(phoff)
        table = f.read(phentsize * phnum)
    return [struct.unpack_from("<IIQQQQQQ", table, i * phentsize) for i in range(phnum)]


def _without_section_table(head: bytes) -> bytes:
    """The ELF header without the fields that locate the section headers (e_shoff, e_shnum,
    e_shstrndx), which a strip rewrites and the loader never reads."""
    return head[:40] + bytes(8) + head[48:60] + bytes(4)


def same_segments(a: str, b: str, ha: list, hb: list) -> bool:
    """The loaded segments of `b` are those of `a`, byte for byte (the ELF header, mapped
    with the first segment, but for where the section headers are)."""
    with open(a, "rb") as fa, open(b, "rb") as fb:
        if _without_section_table(fa.read(64)) != _without_section_table(fb.read(64)):
            return False
        for pa, pb in zip(ha, hb, strict=True):
            if pa[0] != PT_LOAD:
                continue
            start = 64 if pa[2] == 0 else 0  # the ELF header: compared above
            fa.seek(pa[2] + start)
            fb.seek(pb[2] + start)
            left = pa[5] - start
            while left > 0:
                n = min(left, CHUNK)
                if fa.read(n) != fb.read(n):
                    return False
                left -= n
    return True


def maps_the_same(original: str, stripped: str) -> bool:
    ha, hb = program_headers(original), program_headers(stripped)
    if not ha or len(ha) != len(hb):
        return False
    for pa, pb in zip(ha, hb, strict=True):
        # Everything but the offset in the file: type, flags, addresses, sizes, alignment.
        if pa[:2] != pb[:2] or pa[3:] != pb[3:]:
            return False
        if pb[0] == PT_LOAD and ((pb[3] - pb[2]) % PAGE or pb[7] % PAGE):
            return False
    return same_segments(original, stripped, ha, hb)


def strip_one(path: str) -> int | None:
    """The bytes saved by stripping `path`: 0 if there was nothing to strip, None if the strip
    would change what the loader maps (then `path` is left as it was)."""
    tmp = path + ".stripped"
    try:
        subprocess.run(["strip", "--strip-unneeded", "-o", tmp, path], check=True)
        saved = os.path.getsize(path) - os.path.getsize(tmp)
        if saved <= 0:
            return 0
        if not maps_the_same(path, tmp):
            return None
        shutil.copymode(path, tmp)
        os.replace(tmp, path)
        return saved
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def main(dirs: list[str]) -> int:
    if not dirs:
        raise SystemExit("usage: strip.py DIR...")
    if shutil.which("strip") is None:
        raise SystemExit("strip.py: no `strip` on PATH (binutils)")
    stripped, kept, saved = 0, [], 0
    for top in dirs:
        for root, _, files in os.walk(top):
            for name in sorted(files):
                path = os.path.join(root, name)
                if not is_shared_object(path):
                    continue
                n = strip_one(path)
                if n is None:
                    kept.append(os.path.relpath(path, top))
                elif n:
                    stripped, saved = stripped + 1, saved + n
    print(f"strip: {stripped} shared objects stripped, {saved / 2**20:.0f} MB saved")
    for path in kept:
        print(f"strip: kept as it is (stripped, its segments would move): {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
