"""`tap serve SPEC`: serve a policy over the openpi websocket protocol (tap_core.policies.serve),
for `remote:` specs on another machine's workbench and for openpi clients."""

from __future__ import annotations

import signal
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Annotated

import tyro

from tap_core.cli._tyro import parse
from tap_core.errors import ConfigError
from tap_core.policies.base import load_policy
from tap_core.policies.remote import FEATURES_KEY
from tap_core.policies.serve import PolicyServer
from tap_core.policies.spec import PolicyRef
from tap_core.policies.wire_server import KEY_ENV


@dataclass
class ServeArgs:
    """Serve one policy over the openpi websocket protocol (msgpack + numpy, no pickle)."""

    spec: Annotated[tyro.conf.Positional[str], tyro.conf.arg(metavar="SPEC")]
    """the policy: a checkpoint path or KIND:PATH (tap:, qwen_fast:, callable:, a registered kind)"""
    host: str = "127.0.0.1"  # the address to listen on (0.0.0.0: every interface)
    port: int = 8000  # the port (0: any free one, printed)

    def __post_init__(self) -> None:
        if not 0 <= self.port <= 65535:
            raise ConfigError(f"--port must be between 0 and 65535, got {self.port}")


def run(argv: Sequence[str], prog: str) -> int:
    """Load the policy, listen, print the remote: spec, serve until interrupted."""
    args = parse(ServeArgs, argv, prog)
    ref = PolicyRef.parse(args.spec)
    if ref.is_expert or ref.is_remote:
        raise ConfigError(f"{args.spec} is not a model to serve: give a checkpoint or KIND:PATH")
    policy = load_policy(str(ref) if ref.spec else f"tap:{ref.path}")
    handler = PolicyServer(policy)
    server = handler.server(args.host, args.port)
    host, port = server.socket.getsockname()[:2]
    meta, feats = handler.metadata, handler.metadata.get(FEATURES_KEY)
    sent = f"{feats['layer']} ({feats['width']} floats a step)" if feats else "none"
    print(f"serving {policy.name} ({', '.join(meta['conditioning'])}; frames "
          f"{'x'.join(map(str, meta['image_size'] or ['any']))}; extensions "
          f"{', '.join(meta['extensions']) or 'none'}; features {sent}) at ws://{host}:{port}"
          + (f", API key from {KEY_ENV}" if handler.api_key else ""), flush=True)
    print(f"use it as   remote:ws://{'127.0.0.1' if host == '0.0.0.0' else host}:{port}",
          flush=True)
    signal.signal(signal.SIGTERM, signal.default_int_handler)  # a stop ends like Ctrl-C
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        server.shutdown()
    print(f"served {handler.requests} requests", flush=True)
    return 0
