"""The `avatarbooth` command.

Every feature module owns its subcommands: it defines ``register(subparsers)`` which adds
parsers whose ``func`` attribute is called with the parsed arguments and returns the process
exit code. Modules keep heavy imports (cv2, dlib, zmq) inside their command functions so that
``avatarbooth --help`` stays fast. Every subcommand that reports takes ``--json``.
"""
from __future__ import annotations

import argparse
import importlib
import sys

#: modules that contribute subcommands, in the order they appear in ``--help``
COMMAND_MODULES = [
    "avatarbooth.runtime.commands",      # launch capture status nodes topics echo trace record replay messages reprocess forget
    "avatarbooth.rig.commands",          # rig build | info | preview
    "avatarbooth.nodes.landmark_detector.commands",  # landmarks, licences
    "avatarbooth.nodes.face_fitter.commands",     # fit-face
    "avatarbooth.nodes.texture_builder.commands",  # texture
    "avatarbooth.nodes.body_fitter.commands",     # fit-body, gender
    "avatarbooth.nodes.exporter.commands",        # export, validate
    "avatarbooth.synth.commands",        # synth
    "avatarbooth.pipeline",              # process, evaluate, bench
    "avatarbooth.likeness.commands",     # eval-likeness
    "avatarbooth.devices.commands",      # devices, calibrate
    "avatarbooth.avatars",               # avatars (the enrolled avatars of an output folder)
    "avatarbooth.console.commands",      # console (the operator console in the browser)
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="avatarbooth",
        description="Capture booth: one snapshot of a person becomes a rigged VR avatar.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except Exception as exc:  # noqa: BLE001 - one broken feature must not take the others down
            # name the broken feature on stderr (a missing optional driver, a bad install) and
            # keep every other command working: `avatarbooth launch` must not die because the
            # exporter's module failed to import
            print(f"avatarbooth: the commands of {name} are unavailable: {type(exc).__name__}: {exc}",
                  file=sys.stderr)
            continue
        register = getattr(module, "register", None)
        if register is not None:
            register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    func = getattr(args, "func", None)
    if func is None:
        parser.print_help()
        return 2
    try:
        code = func(args)
    except KeyboardInterrupt:
        return 130
    return int(code or 0)


if __name__ == "__main__":
    sys.exit(main())
