// Foxglove Studio's web app as its studio-web package mounts it (App from studio-base), with what a
// host gives it: a layout storage holding ctm's layout only (selected by ?layoutId=ctm), an app
// configuration in memory, and the remote-file data source (?ds=remote-file&ds.url=…mcap).
"use strict";

class OneLayout {
  constructor(data) {
    const savedAt = new Date().toISOString();
    this.layout = { id: "ctm", name: "ctm", permission: "CREATOR_WRITE", baseline: { data, savedAt },
                    working: undefined, syncInfo: undefined };
  }
  async list() { return [this.layout]; }
  async get(_namespace, id) { return id === this.layout.id ? this.layout : undefined; }
  async put(_namespace, layout) { this.layout = layout; return layout; }
  async delete() {}
  async importLayouts() {}
  async migrateUnnamespacedLayouts() {}
}

class MemoryConfiguration {
  constructor() { this.values = new Map(); }
  get(key) { return this.values.get(key); }
  async set(key, value) { this.values.set(key, value); }
  addChangeListener() {}
  removeChangeListener() {}
}

async function main() {
  await initI18n();
  const layout = await (await fetch("/layout.json")).json();
  ReactDOM.render(React.createElement(App, {
    deepLinks: [window.location.href],
    appConfiguration: new MemoryConfiguration(),
    dataSources: [new RemoteDataSourceFactory()],
    layoutStorage: new OneLayout(layout),
    extensionLoaders: [],
    enableGlobalCss: true,
  }), document.getElementById("root"));
}

main().catch((err) => { document.body.textContent = `ctm viewer: ${err}`; });
