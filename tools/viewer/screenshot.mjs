// One screenshot of a ctm log in Foxglove Studio's web app, in headless Chromium.
//
// node screenshot.mjs LOG.mcap LAYOUT.json OUT.png RFC3339-TIME
//
// The web app is Foxglove Studio 1.48.0's (MPL-2.0, the code Lichtblick was forked from), which
// @foxglove/studio-base ships built on npm (assets/: its bundle, chunks, fonts, wasm); no npm
// package ships Lichtblick's web build. It is served here with the log (with the Range requests the
// remote-file source makes) by a server on loopback, and opened with the layout and the time given.
import { execFileSync } from "node:child_process";
import { createReadStream, existsSync, mkdirSync, readdirSync, statSync } from "node:fs";
import { createServer } from "node:http";
import { dirname, extname, join, normalize } from "node:path";
import { fileURLToPath } from "node:url";

import { chromium } from "playwright-core";

const STUDIO_BASE = "@foxglove/studio-base@1.48.0";
const HERE = dirname(fileURLToPath(import.meta.url));
const CACHE = join(HERE, ".cache");
const SIZE = { width: 1800, height: 1050 };
const LOADED_MS = 120000; // until the player has read the log up to the time asked (the raw message panel shows one)
const SETTLE_MS = 15000; // then the plots load the whole log in blocks, the user script compiles in a worker
const CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
  "--disable-component-update", "--disable-sync", "--no-first-run",
  // WebGL for the 3D panel without a GPU: Chromium's software renderer, which it no longer falls back to by itself
  "--use-angle=swiftshader", "--enable-unsafe-swiftshader"];
const TYPES = { ".html": "text/html", ".js": "text/javascript", ".json": "application/json", ".wasm": "application/wasm",
  ".css": "text/css", ".png": "image/png", ".svg": "image/svg+xml", ".ttf": "font/ttf", ".woff2": "font/woff2" };

function studioAssets() {
  const assets = join(CACHE, "package", "assets");
  if (!existsSync(assets)) {
    mkdirSync(CACHE, { recursive: true });
    execFileSync("npm", ["pack", STUDIO_BASE, "--pack-destination", CACHE, "--loglevel=error"], { cwd: CACHE });
    const tarball = readdirSync(CACHE).find((name) => name.endsWith(".tgz"));
    execFileSync("tar", ["-xzf", tarball, "package/assets"], { cwd: CACHE });
  }
  return assets;
}

function routes(log, layout) {
  const modules = join(HERE, "node_modules");
  const assets = studioAssets();
  return (path) => {
    const fixed = { "/": join(HERE, "index.html"), "/app.js": join(HERE, "app.js"), "/layout.json": layout,
      "/run.mcap": log };
    if (path in fixed) return fixed[path];
    for (const [prefix, root] of [["/assets/", assets], ["/react/", join(modules, "react")],
      ["/react-dom/", join(modules, "react-dom")]]) {
      if (path.startsWith(prefix)) return join(root, normalize(path.slice(prefix.length)).replace(/^(\.\.[/\\])+/, ""));
    }
    return undefined;
  };
}

function serve(resolve) {
  return createServer((request, response) => {
    const file = resolve(new URL(request.url, "http://localhost").pathname);
    if (file === undefined || !existsSync(file) || !statSync(file).isFile()) {
      response.writeHead(404).end();
      return;
    }
    const size = statSync(file).size;
    const headers = { "Content-Type": TYPES[extname(file)] ?? "application/octet-stream", "Accept-Ranges": "bytes" };
    const range = /^bytes=(\d+)-(\d*)$/.exec(request.headers.range ?? "");
    if (range) {
      const start = Number(range[1]);
      const end = range[2] ? Math.min(Number(range[2]), size - 1) : size - 1;
      response.writeHead(206, { ...headers, "Content-Range": `bytes ${start}-${end}/${size}`,
        "Content-Length": end - start + 1 });
      if (request.method === "HEAD") return response.end();
      createReadStream(file, { start, end }).pipe(response);
      return;
    }
    response.writeHead(200, { ...headers, "Content-Length": size });
    if (request.method === "HEAD") return response.end();
    createReadStream(file).pipe(response);
  });
}

// The 3D panel's first-use hint would cover the arm.
async function dismissHints(page) {
  const hint = page.getByText("Open settings to configure topics and layers.");
  if (await hint.count()) {
    await hint.locator("xpath=..").locator("button").first().click();
    await page.waitForTimeout(500);
  }
}

async function main([log, layout, out, time]) {
  const server = serve(routes(log, layout));
  await new Promise((done) => server.listen(0, "127.0.0.1", done));
  const origin = `http://127.0.0.1:${server.address().port}`;
  const browser = await chromium.launch({ executablePath: "/usr/bin/chromium", args: CHROMIUM_FLAGS });
  try {
    const page = await browser.newPage({ viewport: SIZE });
    page.on("console", (message) => {
      if (message.type() === "error") console.error(`viewer: ${message.text()}`);
    });
    page.on("pageerror", (err) => console.error(`viewer: ${err}`));
    const query = new URLSearchParams({ layoutId: "ctm", ds: "remote-file", "ds.url": `${origin}/run.mcap`, time });
    await page.goto(`${origin}/?${query}`);
    await page.getByText(/^Event @/).waitFor({ timeout: LOADED_MS });
    await page.waitForTimeout(SETTLE_MS);
    await dismissHints(page);
    await page.screenshot({ path: out });
  } finally {
    await browser.close();
    server.close();
  }
}

await main(process.argv.slice(2));
