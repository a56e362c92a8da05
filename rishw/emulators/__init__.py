"""The emulated chamber: a World and one front-end per instrument, as strict as the hardware.

Never imports rishw.drivers: the emulators are the other side of the wire.
"""
