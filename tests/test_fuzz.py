"""Property tests (hypothesis) of every decoder of bytes from outside: whatever arrives, the decoder
answers with its typed error naming the problem, or decodes — never another exception, never a hang.

Each target of ``tests/fuzz_targets.py`` gets byte-level inputs (random bytes, and valid inputs
with bytes flipped, cut and inserted); the structured decoders also get structure-aware inputs
(a message body, calibration or launch file with one value replaced by anything JSON or msgpack
can hold). The counts of inputs tried per target are printed at the end of the module. The long
coverage-guided run is ``tools/fuzz.sh`` (atheris, ``-m fuzz``).
"""
from __future__ import annotations

import collections
import copy
import json

import msgspec
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests import fuzz_targets as F

settings.register_profile("avatarbooth-fuzz", deadline=None, max_examples=60, database=None,
                          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
FUZZ = settings.get_profile("avatarbooth-fuzz")

TRIED: collections.Counter = collections.Counter()
#: fewer examples for the targets that write files or drive the simulated camera per input
EXAMPLES = collections.defaultdict(lambda: 60, {"capture_folder": 25, "mcap_recording": 40, "launch_file": 40,
                                                "bus_frames": 60, "eos_events": 40, "ptp_transport": 25})


@pytest.fixture(scope="module", autouse=True)
def _report(request):
    yield
    F.cleanup()
    tr = request.config.pluginmanager.get_plugin("terminalreporter")
    capture = request.config.pluginmanager.get_plugin("capturemanager")
    if tr is not None and capture is not None:
        with capture.global_and_fixture_disabled():   # printed on the terminal, not into the captured output
            tr.write_line("")
            tr.write_line(f"hypothesis inputs tried per target ({sum(TRIED.values())} in all):")
            for name, n in sorted(TRIED.items()):
                tr.write_line(f"  {name:28s} {n:6d}")


@st.composite
def mutated(draw, seeds):
    """A seed with a few bytes overwritten, ranges cut out or random bytes inserted."""
    data = bytearray(draw(st.sampled_from(seeds)))
    for _ in range(draw(st.integers(0, 6))):
        op = draw(st.sampled_from(("flip", "cut", "insert", "truncate")))
        i = draw(st.integers(0, len(data)))
        if op == "flip" and data:
            data[min(i, len(data) - 1)] = draw(st.integers(0, 255))
        elif op == "cut":
            del data[i:i + draw(st.integers(1, 64))]
        elif op == "insert":
            data[i:i] = draw(st.binary(min_size=1, max_size=16))
        else:
            del data[i:]
    return bytes(data)


def byte_inputs(target: F.Target):
    seeds = target.seeds()
    return st.one_of(st.binary(max_size=512), mutated(seeds))


#: anything a JSON/YAML/msgpack document can hold, with the awkward corners (huge ints, inf, NaN, deep nesting)
LEAVES = st.one_of(st.none(), st.booleans(), st.integers(), st.integers(min_value=2**63, max_value=2**70),
                   st.floats(), st.text(max_size=20), st.binary(max_size=20))
VALUES = st.recursive(LEAVES, lambda c: st.one_of(st.lists(c, max_size=4), st.dictionaries(st.text(max_size=8), c, max_size=4)),
                      max_leaves=12)


@st.composite
def tree_mutation(draw, base, values=VALUES, keep_bytes=True):
    """``base`` (nested dicts/lists) with one node replaced by any value, deleted, or a key added."""
    doc = copy.deepcopy(base)
    paths, stack = [], [((), doc)]
    while stack:
        path, node = stack.pop()
        paths.append(path)
        items = node.items() if isinstance(node, dict) else enumerate(node) if isinstance(node, list) else ()
        stack.extend((path + (k,), v) for k, v in items)
    path = draw(st.sampled_from(paths))
    parent = doc
    for k in path[:-1]:
        parent = parent[k]
    op = draw(st.sampled_from(("replace", "delete", "add")))
    if not path:
        doc = draw(values)
    elif op == "replace":
        parent[path[-1]] = draw(values)
    elif op == "delete":
        del parent[path[-1]]
    elif isinstance(parent, dict):
        parent[draw(st.text(max_size=8))] = draw(values)
    else:
        parent.append(draw(values))
    if not keep_bytes:
        doc = json.loads(json.dumps(doc, default=lambda b: b.hex() if isinstance(b, bytes) else str(b)))
    return doc


def run(name: str, data: bytes) -> None:
    TRIED[name] += 1
    F.run_one(F.targets()[name], data)


# ---------------------------------------------------------------------------- byte-level, every target

@pytest.mark.parametrize("name", sorted(F.targets()))
def test_byte_inputs_get_the_typed_error_or_decode(name):
    target = F.targets()[name]

    @settings(FUZZ, max_examples=EXAMPLES[name])
    @given(byte_inputs(target))
    def check(data):
        run(name, data)

    check()


# ---------------------------------------------------------------------------- structure-aware

SCHEMAS = [m.schema for m in F.example_messages()]


@pytest.mark.parametrize("schema", SCHEMAS)
def test_message_bodies_with_any_field_value_get_a_message_error(schema):
    """The schema's real body (a msgpack map, arrays as frame references) with one value replaced."""
    frames = F.message_frames(next(m for m in F.example_messages() if m.schema == schema))
    body = msgspec.msgpack.decode(frames[1])

    @settings(FUZZ, max_examples=40)
    @given(tree_mutation(body), st.lists(st.binary(max_size=64), max_size=3), st.booleans())
    def check(doc, extra, keep):
        try:
            raw = msgspec.msgpack.encode(doc)
        except (TypeError, OverflowError):    # a value msgpack itself cannot hold never reaches a node
            return
        run(f"schema_{schema}", F.join([raw, *(frames[2:] if keep else extra)]))

    check()


def test_calibration_documents_with_any_field_value_get_a_calibration_error():
    base = json.loads(F.calibration_seeds()[0])

    @settings(FUZZ, max_examples=80)
    @given(tree_mutation(base, keep_bytes=False))
    def check(doc):
        run("calibration_file", json.dumps(doc).encode())

    check()


def test_launch_files_with_any_field_value_get_a_launch_error():
    base = yaml.safe_load(F.launch_seeds()[0])

    @settings(FUZZ, max_examples=60)
    @given(tree_mutation(base, keep_bytes=False))
    def check(doc):
        run("launch_file", yaml.safe_dump(doc).encode())

    check()


def test_hello_frames_with_any_field_value_are_refused_not_crashing_the_bus():
    hello = {"node": "face_fitter", "group": "face_fitter", "replica": 0, "pid": 1, "inputs": ["FaceLandmarks"],
             "join": True, "window": 1, "join_deadline_s": None}
    index = F.BUS_COMMANDS.index

    @settings(FUZZ, max_examples=60)
    @given(tree_mutation(hello, keep_bytes=False))
    def check(doc):
        frame = json.dumps(doc).encode()
        stats = F.join([b"h", b"w1", json.dumps(doc.get("node") if isinstance(doc, dict) else doc).encode()])
        run("bus_frames", F.CMD_SEP.join([bytes([index(b"HELLO")]) + F.join([b"w1", frame]),
                                          bytes([index(b"HB")]) + stats,
                                          bytes([index(b"CTL")]) + F.join([b"c", b'{"cmd": "workers"}'])]))

    check()
