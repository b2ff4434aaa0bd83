"""``stereopatch-policy-server MODULE:FACTORY`` (or ``python -m stereopatch_policy_server``): serve the
adapter that ``FACTORY(**kwargs)`` returns.

``MODULE`` is an importable module (``stereopatch_policy_server.torch_module``) or a path to a
``.py`` file. When the server is ready it prints one JSON line on stdout, ``{"url": "ws://...",
"token_file": PATH or null, "policy": NAME, "capabilities": [...], "pid": PID}``, so that a parent
process can read where to connect; everything else goes to stderr. The token: ``--token-file PATH``
reads it from PATH (a file other users may read is refused) or, when PATH does not exist, writes a
new one there (kept); else ``$STEREOPATCH_POLICY_TOKEN``; else a new token is written to the default
file of the port (0600, removed on exit). ``--no-token`` serves without one, on loopback only.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import json
import logging
import os
import signal
import sys
from pathlib import Path
from typing import Any, Callable

from . import protocol as P
from .token import TOKEN_ENV, check_token_text, default_token_path, is_loopback, new_token, read_token_file, \
    write_token_file


def load_factory(spec: str) -> Callable[..., Any]:
    """``module:attr`` or ``path/to/file.py:attr`` -> the callable; ValueError says what is wrong."""
    mod_name, sep, attr = spec.rpartition(":")
    if not sep or not mod_name or not attr:
        raise ValueError(f"adapter must be MODULE:FACTORY (e.g. stereopatch_policy_server.torch_module:example), "
                         f"got {spec!r}")
    try:
        if mod_name.endswith(".py"):
            path = Path(mod_name).resolve()
            if not path.is_file():
                raise ValueError(f"no such file {mod_name!r}")
            s = importlib.util.spec_from_file_location(f"_policy_adapter_{path.stem}", path)
            module = importlib.util.module_from_spec(s)
            s.loader.exec_module(module)
        else:
            module = importlib.import_module(mod_name)
    except ImportError as e:
        raise ValueError(f"cannot import {mod_name!r}: {e}") from None
    fn = getattr(module, attr, None)
    if not callable(fn):
        raise ValueError(f"{mod_name!r} has no callable {attr!r}")
    return fn


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="stereopatch-policy-server", description=__doc__.split("\n\n")[0])
    p.add_argument("adapter", help="MODULE:FACTORY or FILE.py:FACTORY returning a PolicyAdapter")
    p.add_argument("--kwargs", default="{}", help="JSON map of keyword arguments for the factory")
    p.add_argument("--host", default="127.0.0.1", help="bind address (default loopback; others need a token)")
    p.add_argument("--port", type=int, default=0, help="port (default: any free one)")
    p.add_argument("--token-file", help="read the token from this file (or write a new one there)")
    p.add_argument("--no-token", action="store_true", help="serve without a token (loopback only)")
    p.add_argument("--allow-host", action="append", default=[], help="a Host name to accept besides IPs/localhost")
    p.add_argument("--allow-origin", action="append", default=[], help="a web Origin to accept (default: none)")
    p.add_argument("--max-message-mb", type=float, default=P.DEFAULT_MAX_MESSAGE_BYTES / 2 ** 20)
    p.add_argument("--max-batch", type=int, default=P.DEFAULT_MAX_BATCH)
    p.add_argument("--max-image-side", type=int, default=P.DEFAULT_MAX_IMAGE_SIDE)
    p.add_argument("--threads", type=int, help="torch threads (torch.set_num_threads) when torch is installed")
    p.add_argument("-v", "--verbose", action="store_true")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, stream=sys.stderr,
                        format="%(levelname)s %(name)s: %(message)s")

    def fail(msg: str) -> int:
        print(f"stereopatch-policy-server: error: {msg}", file=sys.stderr)
        return 2

    if args.no_token and not is_loopback(args.host):
        return fail(f"--no-token is allowed on loopback only, not on {args.host!r}")
    if args.no_token and args.token_file:
        return fail("--no-token and --token-file exclude each other")
    try:
        kwargs = json.loads(args.kwargs)
        if not isinstance(kwargs, dict):
            raise ValueError("--kwargs must be a JSON map")
        limits = P.Limits(max_message_bytes=int(args.max_message_mb * 2 ** 20), max_batch=args.max_batch,
                          max_image_side=args.max_image_side)
        token, token_path, generated = None, None, False
        if not args.no_token:
            if args.token_file:
                token_path = Path(args.token_file).expanduser()
                if token_path.exists():
                    token = read_token_file(token_path, private=True)
                else:
                    token = new_token()
                    write_token_file(token_path, token)
            elif os.environ.get(TOKEN_ENV, "").strip():
                token = check_token_text(os.environ[TOKEN_ENV].strip())
            else:
                token, generated = new_token(), True
        if args.threads:
            try:
                import torch
                torch.set_num_threads(args.threads)
            except ImportError:
                pass
        factory = load_factory(args.adapter)
    except (ValueError, json.JSONDecodeError) as e:
        return fail(str(e))
    try:
        adapter = factory(**kwargs)
    except Exception as e:  # the factory's own failure: one line
        return fail(f"{args.adapter}({', '.join(kwargs)}) failed: {type(e).__name__}: {e}")
    from .server import PolicyServer

    try:
        server = PolicyServer(adapter, host=args.host, port=args.port, token=token, allow_hosts=args.allow_host,
                              allow_origins=args.allow_origin, limits=limits).start()
    except (ValueError, OSError) as e:
        return fail(str(e))
    if generated:
        token_path = write_token_file(default_token_path(server.port), token)
    signal.signal(signal.SIGTERM, lambda *_: server.close())
    print(json.dumps({"url": server.url, "token_file": None if token_path is None else str(token_path),
                      "policy": server.name, "capabilities": server.capabilities, "pid": os.getpid()}), flush=True)
    print(f"policy server: serving {server.name!r} on {server.url}"
          + (f"; token in {token_path} (mode 0600)" if token_path else "; no token (loopback only)"), file=sys.stderr)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.close()
        if generated and token_path is not None:
            token_path.unlink(missing_ok=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
