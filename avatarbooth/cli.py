"""The `avatarbooth` command.

Every feature module owns its subcommands: it defines ``register(subparsers)``, which adds
parsers whose ``func`` attribute is called with the parsed arguments and returns the process
exit code. Where each command sits in ``avatarbooth --help`` is decided here, in one table
(:data:`PLACEMENT`): the operator's commands at the top, the rest in groups a developer reaches
for (``stage``, ``eval``, ``bench``, ``bus``; ``rig`` and ``calibrate`` group themselves).
Modules keep heavy imports (cv2, dlib, zmq) inside their command functions so that
``avatarbooth --help`` stays fast. Every subcommand that reports takes ``--json``.
"""
from __future__ import annotations

import argparse
import importlib
import sys

#: modules that contribute subcommands
COMMAND_MODULES = [
    "avatarbooth.runtime.commands",
    "avatarbooth.runtime.bus_commands",
    "avatarbooth.console.commands",
    "avatarbooth.avatars",
    "avatarbooth.nodes.exporter.commands",
    "avatarbooth.pipeline.commands",
    "avatarbooth.pipeline.scaling",
    "avatarbooth.devices.commands",
    "avatarbooth.nodes.landmark_detector.commands",
    "avatarbooth.nodes.face_fitter.commands",
    "avatarbooth.nodes.texture_builder.commands",
    "avatarbooth.nodes.body_fitter.commands",
    "avatarbooth.synth.commands",
    "avatarbooth.rig.commands",
    "avatarbooth.nodes.room.commands",
    "avatarbooth.likeness.commands",
]

#: the groups below the operator's commands, with their one-line help
GROUPS = {
    "stage": "run one stage of the pipeline on photos or a capture folder",
    "eval": "accuracy against ground truth (synthetic captures, annotated photos)",
    "bench": "timings beside the paper's Table 1 and the budgets",
    "bus": "look into a running station: messages, topics, traces, recordings, keys",
}

#: a module's command name -> (group, name in that group); a command not listed stays at the top
PLACEMENT = {
    "landmarks": ("stage", "landmarks"),
    "fit-face": ("stage", "fit-face"),
    "fit-face-model": ("stage", "fit-face-model"),
    "fit-head-model": ("stage", "fit-head-model"),
    "texture": ("stage", "texture"),
    "fit-body": ("stage", "fit-body"),
    "gender": ("stage", "gender"),
    "gender-train": ("stage", "gender-train"),
    "export": ("stage", "export"),
    "evaluate": ("eval", "captures"),
    "landmarks-eval": ("eval", "landmarks"),
    "eval-texture": ("eval", "texture"),
    "eval-body": ("eval", "body"),
    "gender-eval": ("eval", "gender"),
    "eval-likeness": ("eval", "likeness"),
    "bench": ("bench", "station"),
    "bench-face": ("bench", "face"),
    "bench-texture": ("bench", "texture"),
    "bench-body": ("bench", "body"),
    "bench-export": ("bench", "export"),
    "bench-transport": ("bench", "transport"),
    "bench-journal": ("bench", "journal"),
    "bench-scaling": ("bench", "scaling"),
    "nodes": ("bus", "nodes"),
    "topics": ("bus", "topics"),
    "echo": ("bus", "echo"),
    "trace": ("bus", "trace"),
    "record": ("bus", "record"),
    "replay": ("bus", "replay"),
    "messages": ("bus", "messages"),
    "keys": ("bus", "keys"),
}


def command_error(message: str, code: int = 1) -> int:
    """A command's error: one line on stderr naming the input and what to do; returns ``code``
    (1 for a failure, 2 for a usage error) for the command to return."""
    text = str(message).rstrip()
    sys.stderr.write((text if text.startswith("avatarbooth") else f"avatarbooth: {text}") + "\n")
    sys.stderr.flush()
    return code


class _Placer:
    """What a module's ``register`` sees as ``subparsers``: ``add_parser`` puts the command where
    :data:`PLACEMENT` says (the top level or a group)."""

    def __init__(self, top, groups: dict):
        self.top = top
        self.groups = groups

    def add_parser(self, name: str, **kwargs):
        group, new_name = PLACEMENT.get(name, (None, name))
        target = self.top if group is None else self.groups[group]
        parser = target.add_parser(new_name, **kwargs)
        if group is not None:
            parser.prog = f"avatarbooth {group} {new_name}"
        return parser


def capture_overrides(args: argparse.Namespace) -> dict:
    """The per-capture overrides an operator's flags ask for (``capture`` and ``process`` share
    them): gender, body preset, generic face, no helmet, hair style. Raises ValueError naming a
    hair style that does not exist."""
    overrides: dict = {}
    if getattr(args, "gender", None):
        overrides["gender"] = args.gender
    if getattr(args, "body_preset", None):
        overrides["body_preset"] = args.body_preset
    if getattr(args, "generic_face", False):
        overrides["generic_face"] = True
    if getattr(args, "no_helmet", False):
        overrides["helmet"] = False
    if getattr(args, "hair", None):
        from avatarbooth.rig.hair_fit import hair_override

        overrides.update(hair_override(args.hair))
    return overrides


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="avatarbooth",
        description="Capture booth: one snapshot of a person becomes a rigged VR avatar.",
    )
    top = parser.add_subparsers(dest="command", metavar="COMMAND")
    modules = []
    for name in COMMAND_MODULES:
        try:
            modules.append(importlib.import_module(name))
        except Exception as exc:  # noqa: BLE001 - one broken feature must not take the others down
            # name the broken feature on stderr (a missing optional driver, a bad install) and
            # keep every other command working: `avatarbooth launch` must not die because the
            # exporter's module failed to import
            print(f"avatarbooth: the commands of {name} are unavailable: {type(exc).__name__}: {exc}",
                  file=sys.stderr)
    operator = _Placer(top, {})
    groups = {}
    # the operator's commands first, then the groups, in --help
    for module in modules:
        register = getattr(module, "register", None)
        if register is not None:
            register(_OnlyTop(operator))
    for group, help_text in GROUPS.items():
        gp = top.add_parser(group, help=help_text)
        groups[group] = gp.add_subparsers(dest=f"{group}_command", metavar="COMMAND")
        gp.set_defaults(func=_group_help(gp))
    placer = _Placer(top, groups)
    for module in modules:
        register = getattr(module, "register", None)
        if register is not None:
            register(_OnlyGroups(placer))
    return parser


class _OnlyTop:
    """First pass: only the commands that stay at the top level (so they come first in --help)."""

    def __init__(self, placer: _Placer):
        self.placer = placer

    def add_parser(self, name: str, **kwargs):
        if name in PLACEMENT:
            return argparse.ArgumentParser(add_help=False)   # placed in the second pass
        return self.placer.add_parser(name, **kwargs)


class _OnlyGroups(_OnlyTop):
    """Second pass: only the commands that go into a group."""

    def add_parser(self, name: str, **kwargs):
        if name not in PLACEMENT:
            return argparse.ArgumentParser(add_help=False)   # placed in the first pass
        return self.placer.add_parser(name, **kwargs)


def _group_help(parser: argparse.ArgumentParser):
    def show(args) -> int:
        parser.print_help()
        return 2
    return show


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["evaluate"]:   # the command's name before the commands were grouped
        argv = ["eval", "captures", *argv[1:]]
    args = parser.parse_args(argv)
    func = getattr(args, "func", None)
    if func is None:
        parser.print_help()
        return 2
    from avatarbooth.progress import configure

    configure(json_mode=bool(getattr(args, "json", False)))   # progress: plain lines on stderr with --json
    try:
        code = func(args)
    except KeyboardInterrupt:
        return 130
    return int(code or 0)


if __name__ == "__main__":
    sys.exit(main())
