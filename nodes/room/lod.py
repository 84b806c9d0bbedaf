"""The room's level of detail of an exported avatar (paper §6.2: avatars load into the experience as
processing completes — here within two seconds, in a browser with software WebGL).

The exporter's .vrm carries every animation morph of the rig (15 visemes, the 52 ARKit shapes) on
every face-bearing primitive, and a 2048² body texture. The room drives only the visemes, the
blinks and the look shapes, so :func:`room_lod` writes a copy (``avatar.room.vrm`` beside the
original) that keeps exactly what the room shows and drops the rest:

- morph targets: on every mesh that has them (the face, and on the bare head the eyebrows and
  eyelashes), only those bound by the expressions the room drives (:data:`ROOM_EXPRESSIONS`,
  :data:`ROOM_PRESETS`); the other expressions go, the kept binds are renumbered per mesh, and a
  mesh that none of its kept targets moves loses its targets and its binds;
- each morphed primitive split in two: the triangles touching a vertex that some kept target moves
  (the face) keep the targets; the rest (the body) becomes a primitive without morph targets on
  a new node with the same skin and first-person annotation. A vertex on the cut belongs to both
  halves with the same position; a moved vertex belongs only to the morphed half, so no crack
  opens when the face moves. The browser then builds its morph-target texture and runs its
  morph loop for the face's vertices only;
- images scaled down (area filter) to :data:`TEXTURE_PX` (the face's) or :data:`BODY_TEXTURE_PX`
  (the rest), stored as JPEG when opaque.

Geometry, skin, humanoid, spring bones, first person, look-at and materials are otherwise unchanged.
"""
from __future__ import annotations

import collections
import json
import struct
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from avatarbooth.gltf.glb import ARRAY_BUFFER, ELEMENT_ARRAY_BUFFER, BufferLayout, accessor, pack_glb, read_accessor, read_glb
from avatarbooth.gltf.names import VISEMES

#: the expressions the room drives: the visemes (custom), the VRM blink and look presets (three-vrm
#: applies lookAt of type expression through lookUp/Down/Left/Right), and the VRM mouth presets
#: (bound to the same viseme targets, so they cost nothing)
ROOM_PRESETS = ("blink", "blinkLeft", "blinkRight", "lookUp", "lookDown", "lookLeft", "lookRight",
                "aa", "ih", "ou", "ee", "oh")
ROOM_EXPRESSIONS = tuple(VISEMES)
#: the longest side of a texture in the room (px): the face's, and the rest's (the clothes: flat
#: colours and stripes, seen from a metre or more)
TEXTURE_PX = 1024
BODY_TEXTURE_PX = 512
LOD_NAME = "avatar.room.vrm"
_TYPES = {1: "SCALAR", 2: "VEC2", 3: "VEC3", 4: "VEC4", 16: "MAT4"}
_CTYPE = {np.dtype(np.float32): 5126, np.dtype(np.uint8): 5121, np.dtype(np.uint16): 5123,
          np.dtype(np.uint32): 5125, np.dtype(np.int8): 5120, np.dtype(np.int16): 5122}


def nonzero_rows(arr: np.ndarray) -> np.ndarray:
    """bool (V,): the rows of ``arr`` (V, C) with a nonzero entry (−0.0 counts as zero), one
    comparison per column (a reduction over a short last axis is several times slower)."""
    arr = np.asarray(arr)
    out = arr[:, 0] != 0
    for c in range(1, arr.shape[1]):
        out |= arr[:, c] != 0
    return out


def _json_copy(obj):
    """A deep copy of a parsed glTF document's part (JSON data: dicts, lists, str, numbers, bools,
    None), through the JSON codec — equal to ``copy.deepcopy`` and several times faster."""
    return json.loads(json.dumps(obj))


def _raw(doc: dict, binary: bytes, index: int) -> tuple[np.ndarray, bool]:
    """Accessor ``index`` as stored (no normalisation applied): (array (count, ncomp), normalized)."""
    acc = doc["accessors"][index]
    plain = {**doc, "accessors": [{k: v for k, v in acc.items() if k != "normalized"}]}
    return read_accessor(plain, binary, 0), bool(acc.get("normalized"))


class _Writer:
    """The new document's accessors and bufferViews, tightly packed."""

    def __init__(self):
        self.layout = BufferLayout()
        self.accessors: list[dict] = []
        self.quantised = False      # some data needs KHR_mesh_quantization

    def put(self, arr: np.ndarray, *, normalized: bool = False, target: int | None = ARRAY_BUFFER,
            minmax: bool = False, atype: str | None = None) -> int:
        arr = np.ascontiguousarray(arr)
        rows = arr.reshape(arr.shape[0], -1)
        view = self.layout.add(rows.tobytes(), target)
        kw = {"vmin": rows.min(0), "vmax": rows.max(0)} if minmax and len(rows) else {}
        self.accessors.append(accessor(view, _CTYPE[rows.dtype], len(rows), atype or _TYPES[rows.shape[1]],
                                       normalized=normalized, **kw))
        return len(self.accessors) - 1

    def put_delta(self, arr: np.ndarray, *, minmax: bool = False, moved: np.ndarray | None = None) -> int:
        """A morph target's deltas (V, 3): as normalized int16 (KHR_mesh_quantization; 1/32767 m
        steps, 0.03 mm) when within ±1, else float32; sparse (the moved rows only) when that is
        smaller — a blink moves a tenth of a face's vertices, a viseme most of them. ``moved``:
        :func:`nonzero_rows` of ``arr`` when the caller has it."""
        rows = np.flatnonzero(nonzero_rows(arr) if moved is None else moved)
        n = arr.shape[0]
        if len(rows) == 0:          # moves nothing: an accessor without data is all zeros
            self.accessors.append(accessor(None, 5126, n, "VEC3", **({"vmin": [0, 0, 0], "vmax": [0, 0, 0]} if minmax else {})))
            return len(self.accessors) - 1
        quantised = float(np.abs(arr).max()) <= 1.0
        if quantised:
            self.quantised = True
            stored = np.round(np.asarray(arr, np.float64) * 32767).astype(np.int16)
        else:
            stored = np.asarray(arr, np.float32)
        item = 6 if quantised else 12
        if len(rows) * (item + 2 + 2 * (n >= 65536)) >= n * item * 0.8:
            if quantised:       # int16 VEC3 rows padded to 8 bytes (a vertex stride is a multiple of 4)
                rows4 = np.zeros((n, 4), np.int16)
                rows4[:, :3] = stored
                view = self.layout.add(rows4.tobytes(), ARRAY_BUFFER, 8)
            else:
                view = self.layout.add(np.ascontiguousarray(stored).tobytes(), ARRAY_BUFFER)
            kw = {"vmin": stored.min(0), "vmax": stored.max(0)} if minmax else {}
            self.accessors.append(accessor(view, _CTYPE[stored.dtype], n, "VEC3", normalized=quantised, **kw))
            return len(self.accessors) - 1
        vals = np.ascontiguousarray(stored[rows])
        idx = rows.astype(np.uint16 if n < 65536 else np.uint32)
        iv, vv = self.layout.add(idx.tobytes()), self.layout.add(vals.tobytes())
        sparse = {"count": int(len(rows)), "indices": {"bufferView": iv, "componentType": _CTYPE[idx.dtype]},
                  "values": {"bufferView": vv}}
        kw = {"vmin": np.minimum(vals.min(0), 0), "vmax": np.maximum(vals.max(0), 0)} if minmax else {}
        self.accessors.append(accessor(None, _CTYPE[stored.dtype], n, "VEC3", sparse=sparse, normalized=quantised, **kw))
        return len(self.accessors) - 1

    def copy(self, doc: dict, binary: bytes, index: int, **kw) -> int:
        arr, norm = _raw(doc, binary, index)
        return self.put(arr, normalized=norm, atype=doc["accessors"][index]["type"], **kw)


def kept_targets(doc: dict) -> dict[int, list[int]]:
    """{mesh index: sorted morph-target indices bound by the room's expressions}."""
    vrm = doc["extensions"]["VRMC_vrm"]
    ex = vrm.get("expressions", {})
    binds = [b for n, e in ex.get("preset", {}).items() if n in ROOM_PRESETS for b in e.get("morphTargetBinds", [])]
    binds += [b for n, e in ex.get("custom", {}).items() if n in ROOM_EXPRESSIONS for b in e.get("morphTargetBinds", [])]
    keep: dict[int, set] = {}
    for b in binds:
        mesh = doc["nodes"][b["node"]].get("mesh")
        if mesh is not None:
            keep.setdefault(mesh, set()).add(int(b["index"]))
    return {m: sorted(s) for m, s in keep.items()}


def split_by_motion(tris: np.ndarray, moved: np.ndarray) -> np.ndarray:
    """Which triangles (T, 3) touch a moved vertex (bool (V,)): bool (T,)."""
    return moved[tris].any(axis=1)


def _sub_primitive(w: _Writer, doc, binary, prim: dict, tris: np.ndarray, attrs: dict, deltas: list | None,
                   moved: list | None = None) -> dict:
    """A primitive of the triangles ``tris`` (original vertex indices), its vertices compacted;
    ``moved``: per target, {attribute: :func:`nonzero_rows` of its deltas}."""
    used, local = np.unique(tris.ravel(), return_inverse=True)
    out = {k: v for k, v in prim.items() if k not in ("attributes", "indices", "targets")}
    out["attributes"] = {}
    for name, (arr, norm) in attrs.items():
        out["attributes"][name] = w.put(arr[used], normalized=norm, minmax=name == "POSITION")
    idx = local.reshape(-1, 3).astype(np.uint16 if len(used) < 65536 else np.uint32)
    out["indices"] = w.put(idx.reshape(-1, 1), target=ELEMENT_ARRAY_BUFFER)
    if deltas is not None:
        out["targets"] = [{k: w.put_delta(d[used], minmax=k == "POSITION", moved=None if moved is None else moved[i][k][used])
                           for k, d in t.items()} for i, t in enumerate(deltas)]
    return out


def _lod_mesh(w: _Writer, doc: dict, binary: bytes, mesh: dict, keep: list[int] | None) -> tuple[dict, dict | None]:
    """The mesh with only the ``keep`` targets on its face part, and the mesh of its static part
    (None when nothing is static or the mesh has no targets)."""
    face, body = _json_copy({k: v for k, v in mesh.items() if k != "primitives"}), None
    face["primitives"] = []
    static = []
    for prim in mesh["primitives"]:
        attrs = {n: _raw(doc, binary, i) for n, i in prim["attributes"].items()}
        tris = read_accessor(doc, binary, prim["indices"]).reshape(-1, 3).astype(np.int64)
        if not prim.get("targets"):
            face["primitives"].append(_sub_primitive(w, doc, binary, prim, tris, attrs, None))
            continue
        deltas = [{k: read_accessor(doc, binary, prim["targets"][t][k]) for k in prim["targets"][t]} for t in keep or []]
        n = len(attrs["POSITION"][0])
        rows = [{k: nonzero_rows(d) for k, d in t.items()} for t in deltas]
        moved = np.zeros(n, bool)
        for t in rows:
            for m in t.values():
                moved |= m
        on_face = split_by_motion(tris, moved)
        if on_face.any():
            face["primitives"].append(_sub_primitive(w, doc, binary, prim, tris[on_face], attrs, deltas, rows))
        if not on_face.all():
            static.append(_sub_primitive(w, doc, binary, prim, tris[~on_face], attrs, None))
    if keep is not None:
        names = (mesh.get("extras") or {}).get("targetNames")
        if names:
            face["extras"] = {**mesh["extras"], "targetNames": [names[t] for t in keep]}
        if "weights" in mesh:
            face["weights"] = [mesh["weights"][t] for t in keep]
        if not face["primitives"]:   # no kept target moves anything: the whole mesh is static
            face["primitives"], static = static, []
            face.pop("weights", None)
            face.pop("extras", None)
    if static:
        body = {"name": f"{mesh.get('name', 'mesh')}.static", "primitives": static}
    return face, body


def image_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a PNG's IHDR or a JPEG's start-of-frame header, without decoding;
    None for anything else."""
    if data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) >= 24:
        return struct.unpack(">II", data[16:24])
    if data[:2] == b"\xff\xd8":
        i = 2
        while i + 9 < len(data) and data[i] == 0xFF:
            marker, seg = data[i + 1], struct.unpack(">H", data[i + 2:i + 4])[0]
            if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
                h, w = struct.unpack(">HH", data[i + 5:i + 9])
                return w, h
            i += 2 + seg
    return None


def _decoded(data: bytes, mime: str, px: int) -> np.ndarray | None:
    """The image's pixels when it is larger than ``px`` (else None, without decoding it)."""
    import cv2

    size = image_size(data)
    if size is not None and max(size) <= px:
        return None
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"an embedded {mime} image cannot be decoded")
    return img


def _small_image(data: bytes, mime: str, px: int, img: np.ndarray | None) -> tuple[bytes, str]:
    """The image (``img``: its pixels from :func:`_decoded`) scaled so its longest side is at most
    ``px`` (area filter), JPEG (q 92) when opaque, PNG when it has alpha; the original bytes when
    already small enough."""
    import cv2

    if img is None or max(img.shape[:2]) <= px:
        return data, mime
    h, w = img.shape[:2]
    s = px / max(h, w)
    img = cv2.resize(img, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA)
    if img.ndim == 3 and img.shape[2] == 4:
        ok, buf = cv2.imencode(".png", img)
        return buf.tobytes(), "image/png"
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 92])
    return buf.tobytes(), "image/jpeg"


def _texture_indices(node) -> set[int]:
    """Texture indices of every ``*Texture: {index}`` inside a material (incl. its extensions)."""
    found = set()
    if isinstance(node, dict):
        for k, v in node.items():
            if k.endswith("Texture") and isinstance(v, dict) and isinstance(v.get("index"), int):
                found.add(v["index"])
            found |= _texture_indices(v)
    elif isinstance(node, list):
        for v in node:
            found |= _texture_indices(v)
    return found


def _face_images(doc: dict, meshes: list[dict], accessors: list[dict]) -> set[int]:
    """Images of the face's materials (seen closest, kept sharpest): those most of whose vertices
    lie on the morphed halves of ``meshes`` (the split meshes, with their ``accessors``)."""
    moved: dict[int, list[int]] = {}
    for m in meshes:
        for p in m["primitives"]:
            if "material" in p:
                n = accessors[p["attributes"]["POSITION"]]["count"]
                moved.setdefault(p["material"], [0, 0])[0 if p.get("targets") else 1] += n
    mats = [i for i, (on, off) in moved.items() if on > off]
    tex = set().union(*(_texture_indices(doc["materials"][i]) for i in mats)) if mats else set()
    return {doc["textures"][t]["source"] for t in tex if "source" in doc["textures"][t]}


def room_lod(data: bytes, *, texture_px: int = TEXTURE_PX, body_texture_px: int = BODY_TEXTURE_PX) -> bytes:
    """The room's copy of an exported .vrm (GLB bytes → GLB bytes); see the module docstring."""
    doc, binary = read_glb(data)
    if "VRMC_vrm" not in doc.get("extensions", {}):
        raise ValueError("not a VRM 1.0 file (no VRMC_vrm extension)")
    with ThreadPoolExecutor(1) as pool:   # the images decode (cv2, no GIL) while the meshes are cut
        images = []
        for img in doc.get("images", []):
            if "bufferView" in img:
                v = doc["bufferViews"][img["bufferView"]]
                raw = binary[v.get("byteOffset", 0):v.get("byteOffset", 0) + v["byteLength"]]
                mime = img.get("mimeType", "image/png")
                images.append((raw, mime, pool.submit(_decoded, raw, mime, min(texture_px, body_texture_px))))
            else:
                images.append(None)
        return _room_lod(doc, binary, images, texture_px, body_texture_px)


def _room_lod(doc: dict, binary: bytes, images: list, texture_px: int, body_texture_px: int) -> bytes:
    """:func:`room_lod` on the parsed file, ``images`` [(bytes, mime, future of its pixels) | None]."""
    keep = kept_targets(doc)
    out = _json_copy({k: v for k, v in doc.items() if k not in ("accessors", "bufferViews", "buffers")})
    w = _Writer()
    faces, statics, static_of = [], [], {}
    for mi, mesh in enumerate(doc.get("meshes", [])):
        has_targets = any(p.get("targets") for p in mesh["primitives"])
        face, body = _lod_mesh(w, doc, binary, mesh, keep.get(mi, []) if has_targets else None)
        faces.append(face)
        if body is not None:
            static_of[mi] = len(doc["meshes"]) + len(statics)
            statics.append(body)
    out["meshes"] = faces + statics     # the originals keep their indices
    for skin in out.get("skins", []):
        if "inverseBindMatrices" in skin:
            skin["inverseBindMatrices"] = w.copy(doc, binary, skin["inverseBindMatrices"], target=None)
    for anim in out.get("animations", []):
        for s in anim["samplers"]:
            s["input"] = w.copy(doc, binary, s["input"], target=None, minmax=True)
            s["output"] = w.copy(doc, binary, s["output"], target=None)
    face_images = _face_images(doc, out["meshes"], w.accessors)
    for ii, img in enumerate(out.get("images", [])):
        if images[ii] is not None:
            raw, mime, pixels = images[ii]
            px = texture_px if ii in face_images else body_texture_px
            small, mime = _small_image(raw, mime, px, pixels.result())
            img["bufferView"] = w.layout.add(small)
            img["mimeType"] = mime
    # a node for each static half: the same skin and place, a sibling of the face's node
    vrm = out["extensions"]["VRMC_vrm"]
    annotations = vrm.get("firstPerson", {}).get("meshAnnotations", [])
    parents = {c: p for p, n in enumerate(out["nodes"]) for c in n.get("children", [])}
    for ni, node in enumerate(list(out["nodes"])):
        mi = node.get("mesh")
        if mi not in static_of:
            continue
        new = {k: v for k, v in node.items() if k in ("skin", "translation", "rotation", "scale", "matrix")}
        new["name"] = f"{node.get('name', 'mesh')}.static"
        new["mesh"] = static_of[mi]
        out["nodes"].append(new)
        nj = len(out["nodes"]) - 1
        if ni in parents:
            out["nodes"][parents[ni]].setdefault("children", []).append(nj)
        else:
            for scene in out.get("scenes", []):
                if ni in scene.get("nodes", []):
                    scene["nodes"].append(nj)
        for ann in list(annotations):
            if ann.get("node") == ni:
                annotations.append({**ann, "node": nj})
    # expressions: only the room's, binds renumbered to the kept targets of each bound mesh (the
    # face, eyebrows, eyelashes, ...); a bind on a mesh that none of its kept targets moves goes
    # with that mesh's targets (it moved nothing)
    ex = vrm.get("expressions", {})
    morphed = {mi for mi, m in enumerate(faces) if any(p.get("targets") for p in m["primitives"])}
    for group, names in (("preset", ROOM_PRESETS), ("custom", ROOM_EXPRESSIONS)):
        kept = {}
        for name, e in ex.get(group, {}).items():
            if name not in names:
                continue
            binds = []
            for b in e.get("morphTargetBinds", []):
                mi = doc["nodes"][b["node"]]["mesh"]
                if mi in morphed:
                    binds.append({**b, "index": keep[mi].index(int(b["index"]))})
            if "morphTargetBinds" in e:
                e["morphTargetBinds"] = binds
            kept[name] = e
        if group in ex:
            ex[group] = kept
    if w.quantised:
        for key in ("extensionsUsed", "extensionsRequired"):
            out[key] = sorted(set(out.get(key, [])) | {"KHR_mesh_quantization"})
    out["accessors"] = w.accessors
    binary_out = w.layout.tobytes()
    out["bufferViews"] = w.layout.views
    out["buffers"] = [{"byteLength": len(binary_out)}]
    out.setdefault("asset", {}).setdefault("extras", {})["avatarbooth_room_lod"] = {
        "morph_targets": {str(m): len(k) for m, k in keep.items()}, "texture_px": texture_px,
        "body_texture_px": body_texture_px}
    return pack_glb(out, binary_out)


_locks: dict[Path, threading.Lock] = {}
_locks_guard = threading.Lock()
#: the latest room copies made, kept in memory {resolved path: (mtime_ns, bytes)}: the room serves
#: a new avatar from here in one write, not in file chunks through threads
_recent: collections.OrderedDict = collections.OrderedDict()
RECENT_COPIES = 12


def recent_copy(path: Path) -> bytes | None:
    """The bytes of the room copy at ``path`` when this process made it and the file is unchanged."""
    try:
        key = Path(path).resolve()
        mtime = key.stat().st_mtime_ns
    except OSError:
        return None
    with _locks_guard:
        hit = _recent.get(key)
    return hit[1] if hit is not None and hit[0] == mtime else None


def copy_path(vrm: str) -> str:
    """Where the room's copy of OUT/``vrm`` goes (relative to OUT): beside it, as :data:`LOD_NAME`."""
    return Path(vrm).with_name(LOD_NAME).as_posix()


def room_copy(out: Path, vrm: str) -> str:
    """The room's copy of OUT/``vrm`` (a path relative to OUT), made when missing or older than the
    .vrm; returns its relative path — or ``vrm`` itself, with a printed reason, when the copy cannot
    be made (the room then shows the full file). Thread-safe: the Room node and the index poll may
    ask for the same avatar at once; the second waits for the first's file."""
    from avatarbooth.recording import write_bytes_atomic

    src = Path(out) / vrm
    dst = Path(out) / copy_path(vrm)
    with _locks_guard:
        lock = _locks.setdefault(dst.resolve(), threading.Lock())
    with lock:
        try:
            if dst.exists() and dst.stat().st_mtime_ns >= src.stat().st_mtime_ns:
                return dst.relative_to(out).as_posix()
            data = room_lod(src.read_bytes())
            write_bytes_atomic(dst, data)
            with _locks_guard:
                _recent[dst.resolve()] = (dst.stat().st_mtime_ns, data)
                while len(_recent) > RECENT_COPIES:
                    _recent.popitem(last=False)
            return dst.relative_to(out).as_posix()
        except (OSError, ValueError, KeyError, IndexError) as exc:
            print(f"room: cannot make the room's copy of {src}: {exc}; the room loads the full file", flush=True)
            return vrm
