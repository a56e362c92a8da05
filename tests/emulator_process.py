"""The tests start the emulated chamber as `rishw run --emulated` does."""

from rishw.emulators.process import emulator

__all__ = ["emulator"]
