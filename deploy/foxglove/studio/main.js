// Starts Foxglove Studio (the `App` of @foxglove/studio-base) the way its web build does, with two
// changes: layouts come from memory, holding the MAO-Pose layout that `maopose view` serves as
// layout.json, and nothing is kept between visits. The session to open and the layout to show come
// in the URL (?ds=remote-file&ds.url=/session.mcap&layoutId=maopose), as in the web app.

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

// The live view's server (foxglove-sdk) speaks the Foxglove WebSocket protocol under its current
// name, foxglove.sdk.v1; Studio 1.48 asks for it by its first name, foxglove.websocket.v1, from a
// worker that holds the socket. The protocol is the same under both names, so the page renames
// it on the way to that worker and back.
const OLD_NAME = "foxglove.websocket.v1", NEW_NAME = "foxglove.sdk.v1";
window.Worker = class extends window.Worker {
  postMessage(message, ...rest) {
    if (message?.type === "open" && Array.isArray(message.data?.protocols)) {
      const protocols = message.data.protocols.map((p) => (p === OLD_NAME ? NEW_NAME : p));
      message = { ...message, data: { ...message.data, protocols } };
    }
    super.postMessage(message, ...rest);
  }
  set onmessage(handler) {
    super.onmessage = handler && ((event) => (event.data?.type === "open" && event.data.protocol === NEW_NAME
      ? handler({ data: { ...event.data, protocol: OLD_NAME } }) : handler(event)));
  }
  get onmessage() { return super.onmessage; }
};

// `maopose view` names the session by its path on this server, so that the page works from
// whatever address the browser reached it by; the app wants the whole URL.
function deepLink() {
  const url = new URL(window.location.href);
  const session = url.searchParams.get("ds.url");
  if (session?.startsWith("/")) url.searchParams.set("ds.url", window.location.origin + session);
  return url.href;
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
    deepLinks: [deepLink()],
    appConfiguration: new MemoryAppConfiguration({ enableNewImagePanel: true }),  // the layout's Image panel
    // a session by URL, a live run, or any other MCAP file from this computer
    dataSources: [new RemoteDataSourceFactory(), new FoxgloveWebSocketDataSourceFactory(),
      new McapLocalDataSourceFactory()],
    layoutStorage: new MemoryLayoutStorage([layout]),
    extensionLoaders: [],
    enableGlobalCss: true,
  }), document.getElementById("root"));
}

start().catch((error) => {
  document.body.innerText = `Foxglove Studio did not start: ${error}`;
  console.error(error);
});
