"""A test's own Zenoh client of a router on 127.0.0.1 (a ROS 2 participant's session, a
watcher of the graph): client mode, no scouting, and time to wait for a router that may
still be starting."""

from __future__ import annotations

import zenoh

__all__ = ["client_config"]


def client_config(endpoint: str) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", f'["{endpoint}"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/timeout_ms", "20000")  # (the router may still be starting)
    return conf
