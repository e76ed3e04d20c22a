"""The Foxglove family's own code, from npm, for the tests: Foxglove Studio's JSON Schema parser and
the foxglove message schemas.

No npm package ships Lichtblick's parser (its mcap-support package is private to its repository),
nor Foxglove's mcap-support. @foxglove/studio-base, the core of open-source Foxglove Studio (the
code Lichtblick was forked from), ships the compiled viewer as one webpack bundle, mcap-support
inside it: parseJsonSchema is cut out of that bundle by its module markers, unchanged, and given
the one module it imports. Its parser is the strict one: an object schema without `properties`
throws there (Lichtblick's takes it as empty), a property without a `type` throws in both.

Everything goes into a cache directory (the tests use pytest's, .pytest_cache/, which git ignores),
downloaded once, pinned to exact versions and, for the bundle, to its registry integrity.
"""

from __future__ import annotations

import base64
import hashlib
import json
import shutil
import subprocess
import tarfile
from pathlib import Path

import pytest

STUDIO_BASE = "@foxglove/studio-base@1.48.0"
STUDIO_BASE_INTEGRITY = "sha512-EY8cYoHUm6VyTSVZBdfn5EJK2bRwTfAjH92H5wgAEcnKyeCUyKkxjgwbqO2jKwRJGa+7VPaEHHF167BzFh+N4A=="
BUNDLE = "package/assets/index.js"
MODULE_START = "// CONCATENATED MODULE: ../mcap-support/src/parseJsonSchema.ts\n"
MODULE_END = "// EXTERNAL MODULE:"  # the next module the bundle concatenates
BASE64 = "@protobufjs/base64@1.1.2"  # the bundle's own import for base64 strings (contentEncoding)
FOXGLOVE_SCHEMAS = "@foxglove/schemas@2.1.0"  # what ctm/foxglove_schemas.json was taken from
NPM_TIMEOUT_S = 600


def require_node() -> None:
    missing = [tool for tool in ("node", "npm") if shutil.which(tool) is None]
    if missing:
        pytest.skip(f"no {' or '.join(missing)} here: the viewers' own JavaScript (Foxglove Studio's parseJsonSchema, "
                    "@foxglove/schemas) cannot run; the Python checks of the same schemas still ran")


def npm(args: list[str], cwd: Path) -> None:
    subprocess.run(["npm", *args, "--no-audit", "--no-fund", "--loglevel=error"], cwd=cwd, check=True,
                   timeout=NPM_TIMEOUT_S, capture_output=True)


def npm_install(cache: Path, *packages: str) -> Path:
    """node_modules of `cache` with `packages` at their exact versions."""
    record = cache / "installed.json"
    installed = set(json.loads(record.read_text())) if record.is_file() else set()
    if not set(packages) <= installed:
        cache.mkdir(parents=True, exist_ok=True)
        npm(["install", "--prefix", str(cache), "--save-exact", *packages], cache)  # adds to what is there
        record.write_text(json.dumps(sorted(installed | set(packages))))
    return cache / "node_modules"


def studio_parser(cache: Path) -> Path:
    """A CommonJS module exporting Foxglove Studio's parseJsonSchema, as its bundle has it."""
    module = cache / "parseJsonSchema.js"
    if module.is_file():
        return module
    cache.mkdir(parents=True, exist_ok=True)
    npm(["pack", STUDIO_BASE, "--pack-destination", str(cache)], cache)
    tarball = next(cache.glob("foxglove-studio-base-*.tgz"))
    digest = "sha512-" + base64.b64encode(hashlib.sha512(tarball.read_bytes()).digest()).decode()
    assert digest == STUDIO_BASE_INTEGRITY, f"{tarball.name} is not the {STUDIO_BASE} that was pinned"
    with tarfile.open(tarball) as archive:
        bundle = archive.extractfile(BUNDLE).read().decode()
    start = bundle.index(MODULE_START)
    code = bundle[start:bundle.index(MODULE_END, start)]
    node_modules = npm_install(cache, BASE64)
    module.write_text(f"const base64 = require({json.dumps(str(node_modules / '@protobufjs/base64'))});\n"
                      f"{code}\nmodule.exports = {{ parseJsonSchema }};\n")
    tarball.unlink()  # 36 MB, of which only this module is used
    return module


def parse_channels(parser: Path, channels: list[dict]) -> dict[str, dict]:
    """Each channel's verdict from the viewer's parser (tests/parse_channels.js)."""
    script = Path(__file__).with_name("parse_channels.js")
    done = subprocess.run(["node", str(script), str(parser)], input=json.dumps(channels), capture_output=True,
                          text=True, timeout=60, check=True)
    return json.loads(done.stdout)


def foxglove_schemas(cache: Path, names: list[str]) -> dict[str, dict]:
    """The JSON Schemas of foxglove messages (`foxglove.Log` …) as @foxglove/schemas exports them."""
    node_modules = npm_install(cache, FOXGLOVE_SCHEMAS)
    program = ("const js = require(process.argv[1]); const names = JSON.parse(process.argv[2]);"
               "process.stdout.write(JSON.stringify(Object.fromEntries(names.map("
               "(n) => [n, js[n.replace('foxglove.', '')]]))));")
    done = subprocess.run(["node", "-e", program, str(node_modules / "@foxglove/schemas/jsonschema.js"),
                           json.dumps(names)], capture_output=True, text=True, timeout=60, check=True)
    return json.loads(done.stdout)
