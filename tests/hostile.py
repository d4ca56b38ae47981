"""Hostile inputs of issue 12, built here: pickle bombs, a sparse tar member, a JPEG bomb, deep JSON."""

from __future__ import annotations

import io
import os
import pickle
import signal
import subprocess
import tarfile
import time
from pathlib import Path

import numpy as np
from PIL import Image
from vlmbench_fixture import fake_rlbench_modules


def bytearray_bomb() -> bytes:
    """`bytearray(10**9)` in 32 bytes: a GB allocated by an unbounded unpickler."""
    return b"c__builtin__\nbytearray\n(J\x00\xca\x9a;tR."


def nested_lists(levels: int = 9, width: int = 10) -> list:
    """Each level a list of `width` references to the level below: `width ** levels` leaves, tiny pickle."""
    node: list = []
    for _ in range(levels):
        node = [node] * width
    return node


def laughs_demo(levels: int = 9) -> bytes:
    """A Demo whose random_seed carries the nested lists where the RNG state's numbers belong (the issue's
    644-byte pickle whose repr() in the seed hash takes exponential time)."""
    with fake_rlbench_modules("amsolver") as (Demo, Observation):
        demo = Demo([Observation(step=i) for i in range(4)],
                    random_seed=("MT19937", np.arange(4, dtype=np.uint32), nested_lists(levels)))
        demo.high_level_instructions = ["Grasp the laughing cube."]
        return pickle.dumps(demo, protocol=2)


def deep_list(depth: int = 100_000) -> bytes:
    """A list nested 100k deep (protocol 2: EMPTY_LIST x depth, APPEND x depth-1)."""
    return b"\x80\x02" + b"]" * depth + b"a" * (depth - 1) + b"."


def build_defaults() -> bytes:
    """BUILD setting `__defaults__` on an allowlisted function (numpy's `_frombuffer`)."""
    return b"\x80\x02cnumpy._core.numeric\n_frombuffer\nN}X\x0c\x00\x00\x00__defaults__K\x01\x85s\x86b."


def object_array(claimed: int = 100_000_000) -> bytes:
    """An object-dtype ndarray claiming `claimed` elements with an empty list: segfaults numpy's setstate."""
    return (b"\x80\x02cnumpy._core.multiarray\n_reconstruct\ncnumpy\nndarray\nK\x00\x85C\x01b\x87R"
            b"(K\x01J" + claimed.to_bytes(4, "little") + b"\x85cnumpy\ndtype\nX\x02\x00\x00\x00O8\x89\x88\x87R"
            b"(K\x03X\x01\x00\x00\x00|NNNJ\xff\xff\xff\xffJ\xff\xff\xff\xffK?tb\x89]tb.")


def huge_array() -> bytes:
    """`_reconstruct(ndarray, (10**7, 10**7), 'b')`: 90 TiB asked for by 70 bytes."""
    return (b"\x80\x02cnumpy._core.multiarray\n_reconstruct\ncnumpy\nndarray\nJ\x80\x96\x98\x00J\x80\x96\x98\x00"
            b"\x86C\x01b\x87R.")


def sparse_member_tar(path: Path, member: str, size: int = 1 << 30) -> Path:
    """A ~10 kB GNU tar holding one sparse member of `size` bytes (GNU tar writes sparse members)."""
    work = path.parent / f".sparse-{path.stem}"
    work.mkdir()
    with open(work / member, "wb") as fh:
        fh.truncate(size)
    subprocess.run(["tar", "--sparse", "--format=gnu", "-cf", str(path), "-C", str(work), member], check=True)
    (work / member).unlink()
    work.rmdir()
    return path


def jpeg_bomb(side: int = 9000) -> bytes:
    """A flat JPEG of side x side pixels: small on disk, side*side*3 bytes decoded (232 MiB at 9000)."""
    buf = io.BytesIO()
    Image.new("RGB", (side, side), (90, 120, 30)).save(buf, format="JPEG", quality=10)
    return buf.getvalue()


def deep_json(depth: int = 100_000) -> str:
    return "[" * depth + "]" * depth


def long_number_json(digits: int = 5000) -> str:
    return '{"format": "vlc-dataset", "format_version": ' + "1" * digits + "}"


def rewrite_tar(path: Path, replace: dict[str, bytes]) -> None:
    """Rewrite a shard with some members' contents replaced (same order, same headers otherwise)."""
    with tarfile.open(path) as tar:
        members = [(m, tar.extractfile(m).read()) for m in tar.getmembers()]
    with tarfile.open(path, "w", format=tarfile.USTAR_FORMAT) as tar:
        for m, data in members:
            data = replace.get(m.name, data)
            m.size = len(data)
            tar.addfile(m, io.BytesIO(data))


def add_tar_member(path: Path, name: str, data: bytes) -> None:
    with tarfile.open(path) as tar:
        members = [(m, tar.extractfile(m).read()) for m in tar.getmembers()]
    with tarfile.open(path, "w", format=tarfile.USTAR_FORMAT) as tar:
        for m, d in members:
            tar.addfile(m, io.BytesIO(d))
        info = tarfile.TarInfo(name)
        info.size = len(data)
        tar.addfile(info, io.BytesIO(data))


def wait_until_holding(proc: subprocess.Popen, lock: Path) -> None:
    """Until `proc` holds its run's lock file (the file names the holder's pid), or has ended."""
    while proc.poll() is None and not (lock.is_file() and lock.read_text().strip() == str(proc.pid)):
        time.sleep(0.01)


def kill_after(proc: subprocess.Popen, seconds: float, poll: float = 0.01) -> bool:
    """kill -9 the process group of `proc` after `seconds`; False (and no kill) when it finished first, which
    it must have done successfully."""
    deadline = time.monotonic() + seconds
    while proc.poll() is None and time.monotonic() < deadline:
        time.sleep(poll)
    if proc.poll() is not None:
        assert proc.returncode == 0, proc.stderr.read()
        return False
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    return True


# ---- issue 24 --------------------------------------------------------------------------------------------------

class _Forged:
    """Pickles as whatever `__reduce__` returns (a test helper: the reduce tuple is the attack)."""

    def __init__(self, reduce):
        self._reduce = reduce

    def __reduce__(self):
        return self._reduce


def forged_dtype_demo(offset: int = 1 << 40, kind: str = "offset") -> bytes:
    """A Demo whose RNG keys are a Fortran-ordered array of a `V8` dtype whose BUILD state forges one field: at
    byte `offset` of each 8-byte item (kind "offset"), or an object field with flags 0 (kind "object").
    Only allowlisted globals; numpy's dtype `__setstate__` trusts the state, and copying the array to C order
    then reads (or dereferences) far outside it: the issue's 664-byte segfault."""
    field = (np.dtype("f8"), offset) if kind == "offset" else (np.dtype("O"), 0)
    dtype = _Forged((np.dtype, ("V8", False, True), (3, "|", None, ("a",), {"a": field}, 8, 1, 0)))
    keys = _Forged((np._core.multiarray._reconstruct, (np.ndarray, (0,), b"b"),
                    (1, (2, 2), dtype, True, b"\x01" * 32)))
    with fake_rlbench_modules("amsolver") as (Demo, Observation):
        demo = Demo([Observation(step=i) for i in range(4)], random_seed=("MT19937", keys, 624, 0, 0.0))
        demo.high_level_instructions = ["Grasp the forged cube."]
        return pickle.dumps(demo, protocol=2)


def _crc32c(data: bytes) -> int:
    crc = 0xFFFFFFFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = (crc >> 1) ^ (0x82F63B78 if crc & 1 else 0)
    return crc ^ 0xFFFFFFFF


def _masked_crc(data: bytes) -> int:
    crc = _crc32c(data)
    return ((((crc >> 15) | (crc << 17)) & 0xFFFFFFFF) + 0xA282EAD8) & 0xFFFFFFFF


def tfrecord_claiming(length: int = 1 << 40, pad: int = 60) -> bytes:
    """A TFRecord file of one record whose length header claims `length` bytes, with a valid header CRC (76
    bytes at the default): TensorFlow allocates the claimed size before reading it."""
    head = length.to_bytes(8, "little")
    return head + _masked_crc(head).to_bytes(4, "little") + b"\x00" * pad + b"\x00" * 4


def many_references(n: int = 30_000_000) -> bytes:
    """A list of `n` references to one empty list: 2 bytes each in the pickle (60 MB at the issue's 30M), and
    an unbounded unpickler builds all of them before anything can count them."""
    return pickle.dumps([[]] * n, protocol=4)


def video(path: Path, side: int, frames: int = 2) -> Path:
    """A flat H.264 mp4 of side x side pixels (small on disk: a 199 kB file at 8192)."""
    import av

    with av.open(str(path), "w", format="mp4") as box:
        stream = box.add_stream("libx264", rate=10)
        stream.width = stream.height = side
        stream.pix_fmt = "yuv420p"
        stream.options = {"preset": "ultrafast", "crf": "51"}
        frame = av.VideoFrame.from_ndarray(np.full((side, side, 3), 90, np.uint8), format="rgb24")
        for i in range(frames):
            frame.pts = i
            for packet in stream.encode(frame):
                box.mux(packet)
        for packet in stream.encode():
            box.mux(packet)
    return path


_LAUNCHER = ("import resource, subprocess, sys\n"
             "code = subprocess.call(sys.argv[2:])\n"
             "open(sys.argv[1], 'w').write(str(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss))\n"
             "sys.exit(128 - code if code < 0 else code)\n")


def peak_rss_run(argv: list[str], env: dict[str, str], cwd: Path, timeout: float = 300.0) -> tuple[int, str, int]:
    """(exit code, stdout+stderr, peak RSS in kB) of one command. A small launcher runs it and reports
    `getrusage(RUSAGE_CHILDREN)`: measured in the test process, the child's figure would include the pages the
    (large) test process had when it forked, which Linux counts until exec. A signal death is 128 + signal,
    as a shell reports it."""
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        report = Path(tmp) / "rss"
        res = subprocess.run([argv[0], "-c", _LAUNCHER, str(report), *argv], stdout=subprocess.PIPE,
                             stderr=subprocess.STDOUT, env=env, cwd=cwd, timeout=timeout, start_new_session=True)
        rss = int(report.read_text()) if report.is_file() else 0
    return res.returncode, res.stdout.decode(errors="replace"), rss
