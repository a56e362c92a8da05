"""One measured run, end to end (docs/session.md): the spec, the chamber's instruments, the run."""

from __future__ import annotations

from contextlib import contextmanager
from pathlib import Path

from rishw.session.instruments import Instruments, connect, emulated_sections, sections_from_endpoints, sections_of
from rishw.session.run import Run, RunResult
from rishw.session.spec import SessionSpec, load, presets


@contextmanager
def chamber(cfg, emulated: bool = False, emulator_args: tuple[str, ...] = ()):
    """(instruments, chamber sections, emulator endpoints or None): the chamber config's
    instruments, or those of an emulated chamber started for the purpose (its own process)."""
    if not emulated:
        sections = sections_of(cfg)
        with connect(sections) as inst:
            yield inst, sections, None
        return
    from rishw.emulators.process import emulator

    with emulator(*emulator_args) as (endpoints, _):
        sections = emulated_sections(endpoints, cfg)
        with connect(sections) as inst:
            yield inst, sections, endpoints


def run(spec: SessionSpec, cfg, inst: Instruments, runs_root: Path, sections: dict | None = None,
        progress=None, plan=None) -> RunResult:
    return Run(spec, cfg, inst, runs_root, sections, progress, plan).execute()


__all__ = ["Instruments", "Run", "RunResult", "SessionSpec", "chamber", "connect", "emulated_sections", "load", "presets",
           "run", "sections_from_endpoints"]
