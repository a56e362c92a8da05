"""One module per instrument: a protocol client over a transport it does not choose."""
