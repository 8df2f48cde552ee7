// Starts Foxglove Studio (the `App` of @foxglove/studio-base) the way its web build does, with two
// changes: layouts come from memory, holding the MAO-Pose layout that `maopose view` serves as
// layout.json, and nothing is kept between visits. The session to open and the layout to show come
// in the URL (?ds=remote-file&ds.url=...&layoutId=maopose), as in the web app.

class MemoryLayoutStorage {
  constructor(layouts) { this.layouts = new Map(layouts.map((layout) => [layout.id, layout])); }
  async list() { return [...this.layouts.values()]; }
  async get(_namespace, id) { return this.layouts.get(id); }
  async put(_namespace, layout) { this.layouts.set(layout.id, layout); return layout; }
  async delete(_namespace, id) { this.layouts.delete(id); }
  async importLayouts() {}
}

class MemoryAppConfiguration {
  constructor(values) { this.values = values; }
  get(key) { return this.values[key]; }
  async set(key, value) { this.values[key] = value; }
  addChangeListener() {}
  removeChangeListener() {}
}

async function start() {
  const data = await (await fetch("layout.json")).json();
  const layout = { id: "maopose", name: "MAO-Pose", permission: "CREATOR_WRITE",
    baseline: { data, savedAt: new Date().toISOString() }, working: undefined, syncInfo: undefined };
  // the panels' "open settings" hints would cover the view the layout sets up
  localStorage.setItem("studio.profile-data", JSON.stringify(
    { onboarding: { settingsTooltipShownForPanelTypes: ["3D", "Image", "Plot"] } }));
  await initI18n();
  ReactDOM.render(React.createElement(App, {
    deepLinks: [window.location.href],
    appConfiguration: new MemoryAppConfiguration({ enableNewImagePanel: true }),  // the layout's Image panel
    // a session by URL, or any other MCAP file from this computer; not the live view: its server
    // speaks the SDK's protocol (foxglove.sdk.v1), which Studio 1.48 predates
    dataSources: [new RemoteDataSourceFactory(), new McapLocalDataSourceFactory()],
    layoutStorage: new MemoryLayoutStorage([layout]),
    extensionLoaders: [],
    enableGlobalCss: true,
  }), document.getElementById("root"));
}

start().catch((error) => {
  document.body.innerText = `Foxglove Studio did not start: ${error}`;
  console.error(error);
});
