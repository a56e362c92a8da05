"""One measured run, end to end (docs/session.md): the spec, the chamber's instruments, the run."""

from __future__ import annotations

from contextlib import ExitStack, contextmanager
from pathlib import Path

from rishw import interrupts
from rishw.session.instruments import Instruments, connect, emulated_sections, sections_from_endpoints, sections_of
from rishw.session.run import Run, RunResult
from rishw.session.spec import SessionSpec, load, presets


@contextmanager
def chamber(cfg, emulated: bool = False, emulator_args: tuple[str, ...] = ()):
    """(instruments, chamber sections, emulator endpoints or None): the chamber config's
    instruments, or those of an emulated chamber started for the purpose (its own process).
    Their closing (the turntable stopped again, the emulator ended) is not cut short by a
    signal; an Interrupted that ends the block learns whether the turntable stopped."""
    with ExitStack() as stack:
        endpoints = None
        if emulated:
            from rishw.emulators.process import emulator

            endpoints, _ = stack.enter_context(emulator(*emulator_args))
            sections = emulated_sections(endpoints, cfg)
        else:
            sections = sections_of(cfg)
        inst = stack.enter_context(connect(sections))
        try:
            try:
                yield inst, sections, endpoints
            finally:
                with interrupts.stopping("closing the instruments"):
                    stack.close()
        except interrupts.Interrupted as exc:
            exc.stopped = inst.turntable.how_it_stands
            raise


def run(spec: SessionSpec, cfg, inst: Instruments, runs_root: Path, sections: dict | None = None,
        progress=None, plan=None) -> RunResult:
    return Run(spec, cfg, inst, runs_root, sections, progress, plan).execute()


__all__ = ["Instruments", "Run", "RunResult", "SessionSpec", "chamber", "connect", "emulated_sections", "load", "presets",
           "run", "sections_from_endpoints"]
