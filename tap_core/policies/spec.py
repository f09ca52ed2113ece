"""`PolicyRef`: the one parser of what names a policy, and the one place its trust rule lives.

A reference is one of
- `expert`: the task's scripted expert;
- a bare native checkpoint path (`runs/stage2/final`, `.safetensors` optional): kind `tap`;
- a spec `KIND:PATH[?key=value&...]`: `tap:`, `qwen_fast:` (a model folder), `callable:`
  (`module:function@argument`, a module imported by name), `remote:` (a `ws://` URL of a policy
  server speaking the openpi protocol) or a kind an installed package registers through the
  `tap_workbench.policies` entry-point group.

Trust: the person who starts the server and the installed packages are trusted; a reference
typed into a page or read from a store or a label file is data. `callable:` imports code named
by a string, so it is refused there unless the server was started with TAP_ALLOW_CODE=1
(`check_trusted`), and every path is confined to the roots it is resolved against (`resolve`).
The CLI is the starter's own hand and keeps `callable:`. A `remote:` server is reached from a page
only when it is on this machine (loopback) or its host is on the list the starter gave in
TAP_REMOTE_ALLOW (`host` or `host:port`, comma-separated): a page never opens another URL.

This module imports no torch and nothing else of the package; `tap_core.policies.load_policy`
loads what a reference names.
"""

from __future__ import annotations

import hashlib
import os
import re
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any
from urllib.parse import parse_qsl, urlencode, urlsplit

from tap_core.errors import ConfigError

EXPERT = "expert"
NATIVE = "tap"
CODE_KINDS = frozenset({"callable"})  # kinds whose PATH names a module to import
ALLOW_CODE_ENV = "TAP_ALLOW_CODE"
NETWORK_KINDS = frozenset({"remote"})  # kinds whose PATH is a URL: no file, an allowlist
REMOTE_ALLOW_ENV = "TAP_REMOTE_ALLOW"
REMOTE_SCHEMES = ("ws", "wss")
LOOPBACK = ("localhost", "127.0.0.1", "::1")  # and all of 127.0.0.0/8
SUFFIX = ".safetensors"
MAX_LENGTH = 4096  # characters in a reference
MAX_COMPONENT = 255  # characters in one component of a path (the file systems' limit)
PATH_OPTIONS = frozenset({"fast"})  # options that name a file or folder: confined like the path
MODEL_FILE_SUFFIXES = (".json", ".safetensors", ".jinja", ".txt", ".model")  # a model folder's
_KIND = re.compile(r"^([A-Za-z_][\w-]+):")  # two or more characters: not a drive letter
SPEC_HELP = ("a policy spec is KIND:PATH[?key=value&...], e.g. tap:runs/stage2/final.safetensors, "
             "qwen_fast:/models/tap-3b, callable:my_pkg.module:load@/path/to/weights")


def code_allowed() -> bool:
    """Whether the server's starter opted in to code named by a string (TAP_ALLOW_CODE=1)."""
    return os.environ.get(ALLOW_CODE_ENV) == "1"


def remote_address(url: str) -> tuple[str, int | None]:
    """(host, port) of a policy server's `ws://` / `wss://` URL; ConfigError otherwise."""
    try:
        parts = urlsplit(url)
        port = parts.port
    except ValueError as err:
        raise ConfigError(f"bad policy server URL {url[:80]!r}: {err}") from err
    if parts.scheme not in REMOTE_SCHEMES or not parts.hostname:
        raise ConfigError(f"bad policy server URL {url[:80]!r}: write ws://HOST:PORT (or wss://)")
    if parts.username or parts.password:
        raise ConfigError(f"bad policy server URL {url[:80]!r}: no user or password in it")
    return parts.hostname.lower(), port


def remote_allowed(url: str) -> bool:
    """Whether a page may connect to the policy server at `url`: a loopback host, or a `host` /
    `host:port` on the starter's TAP_REMOTE_ALLOW list. No name is looked up."""
    host, port = remote_address(url)
    if host in LOOPBACK or host.startswith("127."):
        return True
    allowed = {a.strip().lower() for a in os.environ.get(REMOTE_ALLOW_ENV, "").split(",")}
    return host in allowed or f"{host}:{port}" in allowed


@dataclass(frozen=True)
class PolicyRef:
    """A parsed policy reference (see the module docstring)."""

    kind: str  # "expert", "tap", "qwen_fast", "callable" or a registered kind
    path: str  # the checkpoint / folder path, or the callable's target ("" for the expert)
    options: dict[str, str] = field(default_factory=dict)
    spec: bool = True  # written as KIND:PATH (False: a bare checkpoint path or "expert")

    # ------------------------------------------------------------------------- parse
    @classmethod
    def parse(cls, text: Any) -> PolicyRef:
        """The reference `text` names; ConfigError with what is allowed otherwise."""
        if not isinstance(text, str) or not text.strip() or len(text) > MAX_LENGTH:
            raise ConfigError(f"bad policy reference {str(text)[:80]!r}: give a checkpoint "
                              f"path, 'expert' or {SPEC_HELP}")
        text = text.strip()
        if text == EXPERT:
            return cls(EXPERT, "", {}, spec=False)
        match = _KIND.match(text)
        if match is None:
            return cls(NATIVE, _check_path_text(text, "path", text), {}, spec=False)
        rest = text[match.end():]
        path, _, query = rest.partition("?")
        path = path.strip()
        if not path:
            raise ConfigError(f"bad policy spec {text!r}: {SPEC_HELP}")
        try:
            pairs = parse_qsl(query, keep_blank_values=True, strict_parsing=bool(query))
        except ValueError as err:
            raise ConfigError(f"bad options {query!r} in policy spec {text!r}: write "
                              f"?key=value&key=value; {SPEC_HELP}") from err
        options = dict(pairs)
        if len(options) != len(pairs):
            twice = sorted({k for k, _ in pairs if [p[0] for p in pairs].count(k) > 1})
            raise ConfigError(f"bad options in policy spec {text!r}: {', '.join(twice)} "
                              "given more than once")
        for key, value in [("path", path), *((k, options[k]) for k in PATH_OPTIONS & set(options))]:
            _check_path_text(value, key, text)
        return cls(match.group(1), path, options, spec=True)

    @classmethod
    def untrusted(cls, text: Any, roots: Any) -> PolicyRef:
        """A reference typed into a page or read from a file: parsed, refused when it names
        code without the opt-in, and its path confined to `roots` (ConfigError otherwise)."""
        return cls.parse(text).check_trusted().resolve(roots)

    @staticmethod
    def is_spec(text: Any) -> bool:
        """Whether `text` is written as `KIND:PATH` (any kind), not a bare path or the expert."""
        return isinstance(text, str) and _KIND.match(text.strip()) is not None

    def __str__(self) -> str:
        if self.kind == EXPERT:
            return EXPERT
        if not self.spec:
            return self.path
        opts = urlencode(self.options, safe="/:.-_~")  # a value's own '&' or '=' stays its own
        return f"{self.kind}:{self.path}" + (f"?{opts}" if opts else "")

    # ------------------------------------------------------------------------- what it is
    @property
    def is_expert(self) -> bool:
        return self.kind == EXPERT

    @property
    def is_code(self) -> bool:
        """Whether loading it imports a module named by the reference."""
        return self.kind in CODE_KINDS

    @property
    def is_remote(self) -> bool:
        """Whether it names a policy server (a URL), not a file."""
        return self.kind in NETWORK_KINDS

    @property
    def native_file(self) -> Path | None:
        """The safetensors file of a native checkpoint (None for other kinds)."""
        return Path(self.path).with_suffix(SUFFIX) if self.kind == NATIVE else None

    @property
    def target(self) -> str:
        """The name a model is called by default: the file or folder, the factory, or a
        server's `name` option (else remote_HOST_PORT)."""
        if self.is_code:
            return self.path.partition("@")[0].rpartition(":")[2]
        if self.is_remote:
            host, port = remote_address(self.path)
            default = re.sub(r"\W", "_", f"remote_{host}_{port or ''}").rstrip("_")
            return self.options.get("name") or default
        return self.path

    # ------------------------------------------------------------------------- trust
    def check_trusted(self, allow_code: bool | None = None) -> PolicyRef:
        """Itself, or ConfigError when it names code and code is not allowed (by default:
        unless the server was started with TAP_ALLOW_CODE=1)."""
        allowed = code_allowed() if allow_code is None else allow_code
        if self.is_remote and not remote_allowed(self.path):
            raise ConfigError(f"{self.path} is not a policy server this workbench may reach: a "
                              f"page connects only to this machine (loopback) and to the hosts "
                              f"its starter listed in {REMOTE_ALLOW_ENV} (now "
                              f"{os.environ.get(REMOTE_ALLOW_ENV) or 'empty'})")
        if self.is_code and not allowed:
            raise ConfigError(f"{self} names Python code to import ({self.kind}:); the workbench "
                              f"runs such a policy only when its server was started with "
                              f"{ALLOW_CODE_ENV}=1 (the command line takes it as it is)")
        return self

    def resolve(self, roots: Any) -> PolicyRef:
        """The reference with its path found inside the first of `roots` that holds it, as an
        absolute path; a path leaving its root (absolute elsewhere, `..`, a symlink out) is not
        found there. Every option that names a file (PATH_OPTIONS) is found by the same rule in
        that root. Code and the expert have no path to resolve. ConfigError when missing."""
        if self.is_expert or self.is_code or self.is_remote:
            return self
        roots = [roots] if isinstance(roots, (str, Path)) else list(roots)
        tries = [self.path, str(Path(self.path).with_suffix(SUFFIX))] \
            if self.kind == NATIVE else [self.path]
        for root in roots:
            top = Path(root).resolve()
            found = next((p for p in (_inside(top, rel) for rel in tries) if p is not None
                          and (p.is_file() or (self.kind != NATIVE and p.is_dir()))), None)
            if found is None:
                continue
            options = dict(self.options)
            for key in PATH_OPTIONS & set(options):
                where = _inside(top, options[key])
                if where is None or not where.exists():
                    raise ConfigError(f"the policy {self}: its option {key}={options[key]} is "
                                      f"missing from {top}, or lies outside it")
                options[key] = str(where)
            return replace(self, path=str(found), options=options)
        raise ConfigError(f"the policy {self} is missing from "
                          f"{', '.join(map(str, roots)) or '(no folder)'}, or lies outside it")

    # ------------------------------------------------------------------------- files
    def files(self) -> list[Path]:
        """The files its outcome depends on: a native checkpoint, or the model files of a model
        folder (config.json and the weights, tokenizer and processor files beside it, one
        folder deep). A folder without config.json is not a model folder: ConfigError."""
        if self.is_expert or self.is_code or self.is_remote:
            return []
        p = self.native_file or Path(self.path)
        if p.is_file():
            return [p]
        if not p.is_dir():
            return []
        if not (p / "config.json").is_file():
            raise ConfigError(f"{p} is not a model folder (it has no config.json)")
        found = [f for f in [*p.glob("*"), *p.glob("*/*")]
                 if f.suffix in MODEL_FILE_SUFFIXES and f.is_file() and not f.is_symlink()]
        return sorted(found)

    def stamp(self) -> float:
        """When what it names last changed (0 for the expert and code): a cache key."""
        if not self.spec and self.kind == NATIVE:
            return self.native_file.stat().st_mtime
        return max((f.stat().st_mtime for f in self.files()), default=0.0)

    def fingerprint(self) -> str:
        """A hash of what determines its outcome: the weights of a native checkpoint; names,
        sizes and times of a folder's files (not gigabytes of weights); the spec for code and
        for a server."""
        if self.is_expert:
            return EXPERT
        if not self.spec:
            with open(self.native_file, "rb") as f:
                return hashlib.sha256(f.read()).hexdigest()[:16]
        files = self.files()
        if self.kind == NATIVE and files:
            return hashlib.sha256(files[0].read_bytes()).hexdigest()[:16]
        stamp = [(str(f), f.stat().st_size, f.stat().st_mtime_ns) for f in files]
        return hashlib.sha256(repr((str(self), stamp)).encode()).hexdigest()[:16]


def _inside(top: Path, rel: str) -> Path | None:
    """`rel` (relative to `top`, or absolute) resolved, when it lies inside `top`."""
    rel_path = Path(rel)
    found = (rel_path if rel_path.is_absolute() else top / rel_path).resolve()
    return found if found.is_relative_to(top) else None


def _check_path_text(value: str, key: str, text: str) -> str:
    """A path as typed: no NUL and no component longer than a file system allows."""
    if "\x00" in value:
        raise ConfigError(f"bad policy reference {text[:80]!r}: its {key} holds a NUL character")
    if any(len(part) > MAX_COMPONENT for part in re.split(r"[\\/]", value)):
        raise ConfigError(f"bad policy reference {text[:80]!r}: a folder or file name in its "
                          f"{key} is longer than {MAX_COMPONENT} characters")
    return value
