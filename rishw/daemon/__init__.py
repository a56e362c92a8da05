"""`rishw daemon`: a service for the chamber workstation (docs/daemon.md).

queue (the sessions waiting and the history), worker (one session at a time, each as a `rishw
run` process of its own), instruments (their state between runs), app (the HTTP JSON API and
the event stream), service (sockets, signals, systemd notifications).
"""
