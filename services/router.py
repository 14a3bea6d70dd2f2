"""`marl router`: a Zenoh session in router mode (zenohd, where installed, is a drop-in)."""

from __future__ import annotations

from marl_zenoh import bus
from marl_zenoh.services.runtime import StopFlag, log


def run(listen: list[str], config_file: str | None) -> int:
    stop = StopFlag().install()
    session = bus.open_router(listen, config_file)
    try:
        where = ", ".join(listen) if listen else f"the endpoints in {config_file}"
        log.info("router listening on %s (admin space at @/**)", where)
        print(f"router ready on {where}", flush=True)
        while not stop.wait(3600):
            pass
    finally:
        session.close()
    log.info("router stopped: %s", stop.reason)
    return 0
