"""`fdir models`: the model registry (service/registry.py) from the command line, either on the
registry folder and the store that indexes it (`--db`, `--registry`), or through a running
`fdir api` (`--api URL`, the token from $FDIR_API_TOKEN or `--token-file`, as the API takes
it). `list`, `show` and `history` print JSON; `register`, `promote` and `rollback` print one
line. A refusal is a `RegistryError` (one line, exit 2, from the CLI's `main`).
"""

from __future__ import annotations

import argparse
import getpass
import json
import os
import urllib.error
import urllib.parse
import urllib.request

TOKEN_ENV = "FDIR_API_TOKEN"  # the API's (fdir.api.auth), not imported: no FastAPI needed here
DEFAULT_DB = "alerts.db"


def _user() -> str:
    try:
        return getpass.getuser()
    except (KeyError, OSError):  # no login name and no passwd entry (some containers)
        return "operator"


def _reference(versioned: bool | None):
    """NAME or NAME@N (versioned None: either, True: N required, False: N refused)."""
    def parse(text: str) -> tuple[str, int | None]:
        name, at, number = text.rpartition("@")
        if not at:
            name, number = text, None
        elif not number.isdigit() or int(number) < 1:
            raise argparse.ArgumentTypeError(f"{text!r}: the version after @ is a number from 1")
        if not name:
            raise argparse.ArgumentTypeError(f"{text!r}: give the model's name")
        if versioned and number is None:
            raise argparse.ArgumentTypeError(f"{text!r}: give NAME@N, the version to point at")
        if versioned is False and number is not None:
            raise argparse.ArgumentTypeError(f"{text!r}: give the model's name alone")
        return name, None if number is None else int(number)

    return parse


def add_parser(command, formatter_class, positive_float) -> None:
    """The `models` command and its actions, under `command` (the CLI's subcommand maker);
    `positive_float` parses a number > 0."""
    node = command("models", "the model registry: list, show, register, promote, rollback, "
                             "history")
    actions = node.add_subparsers(dest="action", required=True, metavar="ACTION")

    def action(name, help):
        p = actions.add_parser(name, help=help, description=help,
                               formatter_class=formatter_class)
        where = p.add_mutually_exclusive_group()
        where.add_argument("--registry", help="registry folder (default: <db stem>.models/ "
                                              "beside --db)")
        where.add_argument("--api", metavar="URL", type=_api_url,
                           help="a running `fdir api` instead of the folder, e.g. "
                                "http://127.0.0.1:8000")
        p.add_argument("--db", help=f"alert store holding the registry's index, a SQLite file "
                                    f"or postgresql://user@host:port/dbname (default "
                                    f"{DEFAULT_DB}; not with --api)")
        p.add_argument("--create-db", action="store_true",
                       help="create the alert store if --db does not exist")
        p.add_argument("--token-file", help=f"with --api: file holding the API token "
                                            f"(${TOKEN_ENV} comes first, as in the API)")
        p.add_argument("--timeout-s", type=positive_float, default=120.0,
                       help="with --api: give up on an answer after this long")
        p.set_defaults(handler=run)
        return p

    action("list", "every model, its number of versions and its aliases (JSON)")
    p = action("show", "a model's versions and aliases, or with NAME@N that version's card "
                       "(JSON)")
    p.add_argument("reference", metavar="NAME[@N]", type=_reference(None),
                   help="a model, or one of its versions")
    p = action("register", "vet a bundle folder and store it as the model's next version")
    p.add_argument("bundle", metavar="BUNDLE_DIR", help="a bundle folder written by fdir train")
    p.add_argument("--name", required=True, help="the model's name in the registry")
    p.add_argument("--by", default=_user(), help="who registers it (recorded)")
    p = action("promote", "point an alias at a version")
    p.add_argument("reference", metavar="NAME@N", type=_reference(True),
                   help="the model and the version to point at")
    p.add_argument("--alias", default="production", choices=("production", "shadow"),
                   help="the alias to move")
    p.add_argument("--reason", required=True, help="why (recorded in the alias's history)")
    p.add_argument("--by", default=_user(), help="who moves it (recorded)")
    p = action("rollback", "point an alias back at the version its last move came from")
    p.add_argument("reference", metavar="NAME", type=_reference(False), help="the model")
    p.add_argument("--alias", default="production", choices=("production", "shadow"),
                   help="the alias to move back")
    p.add_argument("--reason", default="rollback to the version before",
                   help="why (recorded in the alias's history)")
    p.add_argument("--by", default=_user(), help="who rolls back (recorded)")
    p = action("history", "every move of a model's aliases, oldest first (JSON)")
    p.add_argument("reference", metavar="NAME", type=_reference(False), help="the model")
    p.add_argument("--alias", choices=("production", "shadow"),
                   help="this alias only (default: both)")


def _moved(move: dict) -> str:
    was = "none" if move["from_version"] is None else move["from_version"]
    return (f"{move['alias']} of {move['name']}: {was} -> "
            f"{move['to_version']} (move {move['id']} by {move['by']}: {move['reason']})")


def _local(args):
    from .registry import Registry

    registry = Registry.open(args.db or DEFAULT_DB, root=args.registry, create=args.create_db)
    with registry:
        if args.action == "list":
            return registry.models()
        if args.action == "show":
            name, version = args.reference
            return registry.model(name) if version is None else registry.card(name, version)
        if args.action == "register":
            return registry.register(args.bundle, args.name, args.by)
        if args.action == "promote":
            name, version = args.reference
            return registry.move(name, args.alias, version, args.by, args.reason)
        if args.action == "rollback":
            return registry.rollback(args.reference[0], args.alias, args.by, args.reason)
        return registry.history(args.reference[0], args.alias)


def _refused(reason: str, message: str) -> Exception:
    """A RegistryError, imported only when one is raised: importing the models' vetting loads
    scikit-learn and onnx, half a second of the start-up of every fdir command (this module
    adds its parser to all of them)."""
    from fdir.models.vetting import RegistryError

    return RegistryError(reason, message)


def _token(args) -> str:
    token = os.environ.get(TOKEN_ENV)
    if token is None and args.token_file:
        with open(args.token_file) as f:
            token = f.read()
    if not (token or "").strip():
        raise _refused("no_token", f"changing the registry through --api needs the API "
                       f"token: set {TOKEN_ENV} or give --token-file (by default the API "
                       f"writes it to <db>.token)")
    return token.strip()


def _api_url(text: str) -> str:
    """An argparse type: an http(s) URL with a host (the API's)."""
    parts = urllib.parse.urlsplit(text)
    if parts.scheme not in ("http", "https") or not parts.hostname:
        raise argparse.ArgumentTypeError(f"{text!r}: give the API's URL, e.g. "
                                         "http://127.0.0.1:8000")
    return text


def _call(args, method: str, path: str, body: bytes | None = None,
          content_type: str | None = None, query: dict | None = None):
    url = args.api.rstrip("/") + path + (f"?{urllib.parse.urlencode(query)}" if query else "")
    headers = {} if content_type is None else {"Content-Type": content_type}
    if method != "GET":
        headers["Authorization"] = f"Bearer {_token(args)}"
    request = urllib.request.Request(url, data=body, method=method, headers=headers)
    try:
        with urllib.request.urlopen(request, timeout=args.timeout_s) as response:
            return json.loads(response.read())
    except urllib.error.HTTPError as exc:
        try:
            problem = json.loads(exc.read())
        except ValueError:
            problem = {}
        detail = problem.get("detail", exc.reason)
        if isinstance(detail, list):  # FastAPI's 422: one entry a parameter
            detail = "; ".join(f"{'.'.join(map(str, d.get('loc', [])))}: {d.get('msg')}"
                               for d in detail)
        raise _refused(problem.get("reason") or f"http_{exc.code}",
                       f"{args.api} answered {exc.code}: {detail}") from None
    except (urllib.error.URLError, OSError) as exc:
        why = getattr(exc, "reason", exc)
        raise _refused("unreachable", f"cannot reach the API at {args.api} ({why}); is "
                       f"`fdir api` running there?") from None


def _remote(args):
    from .bundle_archive import pack

    if args.db or args.create_db:
        raise _refused("bad_usage", "--db and --create-db are for a registry folder; "
                       "with --api the API's own store is used")
    quoted = urllib.parse.quote(args.reference[0], safe="") if "reference" in args else None
    if args.action == "list":
        return _call(args, "GET", "/models")["items"]
    if args.action == "show":
        version = args.reference[1]
        return _call(args, "GET", f"/models/{quoted}" +
                     ("" if version is None else f"/versions/{version}"))
    if args.action == "register":
        name = urllib.parse.quote(args.name, safe="")
        return _call(args, "POST", f"/models/{name}/versions", pack(args.bundle),
                     "application/x-tar", {"by": args.by})
    if args.action == "promote":
        body = {"version": args.reference[1], "reason": args.reason, "by": args.by}
        return _call(args, "PUT", f"/models/{quoted}/aliases/{args.alias}",
                     json.dumps(body).encode(), "application/json")
    if args.action == "rollback":
        return _call(args, "POST", f"/models/{quoted}/aliases/{args.alias}/rollback",
                     json.dumps({"reason": args.reason, "by": args.by}).encode(),
                     "application/json")
    if args.alias is not None:
        return _call(args, "GET", f"/models/{quoted}/aliases/{args.alias}/history")["items"]
    return sorted((m for alias in ("production", "shadow")
                   for m in _call(args, "GET", f"/models/{quoted}/aliases/{alias}/history")
                   ["items"]), key=lambda m: m["id"])


def run(args) -> int:
    out = _remote(args) if args.api else _local(args)
    if args.action == "register":
        print(f"{out['name']}@{out['version']} registered ({out['bundle']}, {out['bytes']} "
              f"bytes, by {out['registered_by']})")
    elif args.action in ("promote", "rollback"):
        print(_moved(out))
    else:
        print(json.dumps(out, indent=2))
    return 0
