"""``htp router``: a Zenoh router for the HTP services (default: listens on tcp/127.0.0.1:7447).

Services join it as clients (see common/transport.py for why).  For a multi-host setup run
it with ``--config deploy/configs/router.json5`` (listens on every interface) or with
``--listen tcp/0.0.0.0:7447``.  It declares ``htp/<ns>/alive/router`` and runs until
SIGINT/SIGTERM.
"""
from __future__ import annotations

import argparse
import logging

from common.transport import Keys, Shutdown, add_transport_arguments, open_session, transport_config_from_args

log = logging.getLogger("htp.router")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_transport_arguments(parser, router=True)


def run(args) -> int:
    tc = transport_config_from_args(args, router=True)
    shutdown = Shutdown()
    session = open_session(tc)
    token = session.liveliness().declare_token(Keys(tc.ns).alive("router"))
    where = ", ".join(tc.listen) or "(see config)"
    log.info("router up, listening on %s (namespace %s)", where, tc.ns)
    print(f"htp router listening on {where}", flush=True)
    try:
        shutdown.wait()
    finally:
        log.info("router stopping (%s)", shutdown.reason or "exit")
        token.undeclare()
        session.close()
    return 0
