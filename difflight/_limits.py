"""Resource limits: what an input will need, estimated before anything large is allocated.

A scene file is data a user may get from elsewhere: its frame sizes, tessellation counts and
mesh files are checked against a memory limit before a buffer is allocated or trimesh is
called, and a refusal is one `InputError` line naming the field, the estimate and the limit.

The limit is, in order: an explicit `max_memory` (bytes, or a size like `"8G"`), the
environment variable `DIFFLIGHT_MAX_MEMORY` (the command line's `--max-memory` sets it), or
`DEFAULT_SHARE` of the memory available now (`/proc/meminfo`'s MemAvailable, within a cgroup's
limit). The per-item costs are measured peaks on this project's CPU machine (see
`BENCHMARKS.md`, "Memory per input"), rounded up.
"""

import math
import os
import re
import resource
from pathlib import Path

from ._errors import InputError


MAX_MEMORY_ENV = "DIFFLIGHT_MAX_MEMORY"
DEFAULT_SHARE = 0.75
# Measured: rendering adds ~281 bytes per frame pixel (G-buffer, rays, shading buffers).
RENDER_BYTES_PER_PIXEL = 320
# Measured: ~360 bytes per face for a mesh built, transformed and ray-cast (embree's BVH).
BYTES_PER_FACE = 512
BYTES_PER_VERTEX = 96
# Parsing a text mesh (OBJ) holds its text and token arrays: ~this many bytes per file byte.
TEXT_PARSE_FACTOR = 16
# Scene JSON deeper than this is refused before Python's recursive parser sees it.
MAX_JSON_DEPTH = 64

_UNITS = {"": 1, "b": 1, "k": 2**10, "m": 2**20, "g": 2**30, "t": 2**40}


def parse_size(value, *, what: str = "max_memory") -> int:
    """Bytes from an int, or a size like `"8G"`, `"512MiB"`, `"1.5gb"`."""
    if isinstance(value, int) and not isinstance(value, bool):
        number = value
    else:
        match = re.fullmatch(r"\s*([0-9]*\.?[0-9]+)\s*([kmgtKMGT]?)(i?[bB])?\s*", str(value))
        if match is None:
            raise InputError(f"{what}: expected a size such as 8G or 512M, got {value!r}")
        number = float(match.group(1)) * _UNITS[match.group(2).lower()]
    if not number > 0 or not math.isfinite(number):
        raise InputError(f"{what}: must be > 0, got {value!r}")
    return int(number)


def format_size(count: int | float) -> str:
    count = float(min(count, 2**1000))  # a fuzzed count can be past any float
    for unit, scale in (("TiB", 2**40), ("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
        if count >= scale:
            return f"{count / scale:.3g} {unit}"
    return f"{int(count)} B"


def available_memory() -> int:
    """Memory available to this process now: MemAvailable, within an address-space limit
    and a cgroup v2 limit."""
    available = None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                available = int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    if available is None:
        try:
            available = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (ValueError, OSError, AttributeError):
            available = 8 * 2**30
    try:  # an address-space limit (ulimit -v) leaves what this process has not mapped yet
        soft, _ = resource.getrlimit(resource.RLIMIT_AS)
        if soft != resource.RLIM_INFINITY:
            status = Path("/proc/self/status").read_text()
            mapped = int(re.search(r"VmSize:\s+(\d+) kB", status).group(1)) * 1024
            available = min(available, soft - mapped)
    except (OSError, ValueError, AttributeError):
        pass
    try:
        cgroup = Path("/sys/fs/cgroup")
        limit, used = (cgroup / "memory.max").read_text().strip(), (
            cgroup / "memory.current").read_text().strip()
        if limit != "max":
            available = min(available, int(limit) - int(used))
    except (OSError, ValueError):
        pass
    return max(available, 0)


def memory_limit(max_memory=None) -> int:
    """The limit in bytes (see the module docstring)."""
    if max_memory is not None:
        return parse_size(max_memory)
    if os.environ.get(MAX_MEMORY_ENV, "").strip():
        return parse_size(os.environ[MAX_MEMORY_ENV], what=MAX_MEMORY_ENV)
    return int(DEFAULT_SHARE * available_memory())


class Budget:
    """A running estimate of one input's memory against the limit: `add` refuses the item
    that takes the total over it."""

    def __init__(self, max_memory=None):
        self.limit = memory_limit(max_memory)
        self.total = 0

    def add(self, what: str, estimate: int | float) -> None:
        """Count `estimate` bytes for `what`, or refuse it with an `InputError` (to which the
        caller adds the file and field)."""
        self.total += estimate
        if self.total > self.limit:
            rest = (f" ({format_size(self.total)} with the rest of the input)"
                    if 100 * self.total > 101 * estimate else "")
            raise InputError(
                f"{what} needs about {format_size(estimate)}{rest}, over the memory limit of "
                f"{format_size(self.limit)} (raise it with --max-memory, {MAX_MEMORY_ENV} or "
                "max_memory=)"
            )


def json_depth_error(text: str) -> str | None:
    """A message if JSON `text` nests deeper than `MAX_JSON_DEPTH`, else `None`: a scan
    that does not recurse (brackets inside strings do not count)."""
    depth = 0
    # Strings (with their escapes) and everything but brackets are skipped by the regex.
    for match in re.finditer(r'"(?:[^"\\]|\\.)*"|[\[\]{}]', text):
        token = match.group()
        if token in "[{":
            depth += 1
            if depth > MAX_JSON_DEPTH:
                line = text.count("\n", 0, match.start()) + 1
                return f"nested deeper than {MAX_JSON_DEPTH} levels (at line {line})"
        elif token in "]}":
            depth -= 1
    return None


def primitive_faces(name: str, params: dict) -> int:
    """The face count of a trimesh primitive from its keywords (before building it): every
    keyword that sets a count. An upper bound, within 1.5x of what trimesh builds (tested)."""
    def count(key, default):
        return max(int(params.get(key, default)), 1)

    if name == "icosphere":  # 20 faces, each split in 4 per subdivision
        return 20 * 4 ** min(max(int(params.get("subdivisions", 3)), 0), 64)
    if name in ("uv_sphere", "capsule"):
        # Both revolve a curve of `points` about the axis in `sections`: at most two
        # triangles per segment and section. A given count is rounded up to even, and
        # uv_sphere doubles its sections; capsule's curve is two quarter circles.
        u, v = 32, 64
        if "count" in params:
            given = params["count"] if isinstance(params["count"], list) else [params["count"]] * 2
            u, v = (max(int(c), 1) for c in (given + given)[:2])
            u, v = u + u % 2, (v + v % 2) * (2 if name == "uv_sphere" else 1)
        points = u if name == "uv_sphere" else 2 * (u // 2 + 1)
        return 2 * max(points - 1, 1) * v
    if name == "torus":
        return 2 * count("major_sections", 32) * count("minor_sections", 32)
    if name == "cylinder":  # two fans and a band of two triangles per section
        return 4 * count("sections", 32)
    return 12  # box


def mesh_file_estimate(path: Path) -> tuple[int, str]:
    """`(bytes, what)`: the memory a mesh file will take to load and ray-cast, from its size
    and header (before trimesh reads it); a glTF file's come from its accessors
    (`difflight._gltf`). A header that claims more vertices or faces than the file can hold
    is an `InputError`."""
    size = path.stat().st_size
    ext = path.suffix.lower()
    with path.open("rb") as file:
        head = file.read(65536)
    vertices = faces = None
    if ext == ".ply":
        vertices, faces = _ply_counts(path, head, size)
    elif ext == ".off":
        vertices, faces = _off_counts(path, head, size)
    elif ext == ".stl":
        # Binary STL: 84 header bytes and 50 per triangle; ASCII takes more per triangle.
        faces = max(size - 84, 0) // 50 + 1
        vertices = 3 * faces
    else:  # OBJ: count its vertex and face lines in bounded chunks (as a polygon, a face
        # line may hold several triangles: two, a quad's, are counted per line)
        vertices, faces = _obj_counts(path)
        faces *= 2
        size *= TEXT_PARSE_FACTOR
    estimate = faces * BYTES_PER_FACE + vertices * BYTES_PER_VERTEX + size
    return estimate, f"a mesh of about {vertices:,} vertices and {faces:,} faces"


def _obj_counts(path: Path, chunk: int = 1 << 24) -> tuple[int, int]:
    vertices = faces = 0
    with path.open("rb") as file:
        tail = b"\n"
        while block := file.read(chunk):
            text = tail + block  # a line start split between chunks is seen whole
            vertices += text.count(b"\nv ")
            faces += text.count(b"\nf ")
            tail = text[-2:]
    return vertices, faces


def _header_claim(path: Path, vertices: int, faces: int, size: int, minimum: tuple[int, int]):
    """Refuse counts the file cannot hold: each vertex and face takes at least `minimum`
    bytes."""
    if vertices * minimum[0] + faces * minimum[1] > size:
        raise InputError(
            f"{path}: header claims {vertices:,} vertices and {faces:,} faces, more than "
            f"the file's {size:,} bytes can hold"
        )


def _ply_counts(path: Path, head: bytes, size: int) -> tuple[int, int]:
    end = head.find(b"end_header")
    if not head.startswith(b"ply") or end < 0:
        raise InputError(f"{path}: not a PLY file (no 'ply ... end_header' header)")
    counts = dict.fromkeys((b"vertex", b"face"), 0)
    for line in head[:end].splitlines():
        words = line.split()
        if len(words) == 3 and words[0] == b"element" and words[1] in counts:
            try:
                counts[words[1]] = int(words[2])
            except ValueError:
                text = line.decode(errors="replace")
                raise InputError(f"{path}: bad PLY element count {text!r}") from None
    vertices, faces = counts[b"vertex"], counts[b"face"]
    if vertices < 0 or faces < 0:
        raise InputError(f"{path}: negative PLY element count")
    ascii_format = b"format ascii" in head[:end]
    # Smallest records: "0 0 0\n" / "3 0 1 2\n" in ASCII, 3 bytes / 4 bytes (uint8) binary.
    _header_claim(path, vertices, faces, size, (6, 8) if ascii_format else (3, 4))
    return vertices, faces


def _off_counts(path: Path, head: bytes, size: int) -> tuple[int, int]:
    words = [w for line in head.splitlines()[:8] if not line.strip().startswith(b"#")
             for w in line.split()]
    if not words or not words[0].endswith(b"OFF"):
        raise InputError(f"{path}: not an OFF file (no 'OFF' header)")
    try:
        vertices, faces = int(words[1]), int(words[2])
    except (IndexError, ValueError):
        raise InputError(f"{path}: bad OFF header (expected vertex and face counts)") from None
    if vertices < 0 or faces < 0:
        raise InputError(f"{path}: negative OFF count")
    _header_claim(path, vertices, faces, size, (6, 8))
    return vertices, faces
