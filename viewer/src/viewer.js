// The offline replay page: CesiumJS with its bundled Natural Earth II imagery and the bare
// WGS-84 ellipsoid as ground, so it needs no Cesium ion token and makes no network request
// beyond this folder. It plays one CZML document, named by ?czml=URL (relative to this page)
// or dropped onto the page; ?t=SECONDS starts the clock that far into the episode.
//
// For scripts (the browser test): window.czmlLoaded = {entities, ids, name} once a document is
// shown, window.czmlError = "message" when one could not be loaded (also shown on the page).
"use strict";

(function () {
  const statusBox = document.getElementById("status");

  function showStatus(text, isError) {
    statusBox.textContent = text;
    statusBox.classList.toggle("error", Boolean(isError));
  }

  function fail(where, err) {
    const message = `could not load ${where}: ${err && err.message ? err.message : err}`;
    window.czmlLoaded = undefined;
    window.czmlError = message;
    showStatus(message, true);
    console.error(message);
  }

  // No Cesium ion: an empty token, and nothing below asks ion for anything.
  Cesium.Ion.defaultAccessToken = "";

  const viewer = new Cesium.Viewer("cesiumContainer", {
    baseLayer: Cesium.ImageryLayer.fromProviderAsync(
      Cesium.TileMapServiceImageryProvider.fromUrl(Cesium.buildModuleUrl("Assets/Textures/NaturalEarthII")),
    ),
    terrainProvider: new Cesium.EllipsoidTerrainProvider(),
    baseLayerPicker: false,
    geocoder: false,
    homeButton: true,
    sceneModePicker: true,
    navigationHelpButton: false,
    fullscreenButton: false,
    infoBox: true,
    selectionIndicator: true,
    timeline: true,
    animation: true,
    shouldAnimate: true,
  });
  window.defoneosViewer = viewer;
  // The bundled imagery stops at zoom level 2 and the ground is the bare ellipsoid, so finer
  // globe tiles would add nothing to see; coarser ones load in a fraction of the frames (which
  // matters on a machine that renders WebGL in software).
  viewer.scene.globe.maximumScreenSpaceError = 16;
  window.framesRendered = 0;
  viewer.scene.postRender.addEventListener(() => { window.framesRendered += 1; });

  function startOffset() {
    const t = new URLSearchParams(window.location.search).get("t");
    if (t === null) return 0;
    const seconds = Number(t);
    if (!Number.isFinite(seconds) || seconds < 0) throw new Error(`?t=${t} is not a number of seconds >= 0`);
    return seconds;
  }

  // source: a URL string or an already parsed CZML array; where: what to name in messages.
  async function show(source, where) {
    window.czmlLoaded = undefined;
    window.czmlError = undefined;
    showStatus(`loading ${where} ...`, false);
    try {
      const offset = startOffset();
      const dataSource = await Cesium.CzmlDataSource.load(source);
      viewer.dataSources.removeAll(true);
      await viewer.dataSources.add(dataSource);
      viewer.clockTrackedDataSource = dataSource;
      const clock = viewer.clock;
      clock.currentTime = Cesium.JulianDate.addSeconds(clock.startTime, offset, new Cesium.JulianDate());
      // Frame the drones (where they are at the start time), looking down at 40 degrees; the
      // zones and the rest are a scroll away. A document without drones frames everything.
      const drones = dataSource.entities.values.filter((e) => e.id.startsWith("drone/"));
      await viewer.zoomTo(drones.length ? drones : dataSource, new Cesium.HeadingPitchRange(0, Cesium.Math.toRadians(-40), 0));
      const entities = dataSource.entities.values;
      window.czmlLoaded = { entities: entities.length, ids: entities.map((e) => e.id), name: dataSource.name };
      showStatus(`${dataSource.name || where}: ${entities.length} entities`, false);
    } catch (err) {
      fail(where, err);
    }
  }

  const czml = new URLSearchParams(window.location.search).get("czml");
  if (czml) show(czml, czml);

  // Drag and drop a .czml file from disk.
  const target = document.body;
  target.addEventListener("dragover", (event) => {
    event.preventDefault();
    statusBox.classList.add("dragging");
  });
  target.addEventListener("dragleave", () => statusBox.classList.remove("dragging"));
  target.addEventListener("drop", async (event) => {
    event.preventDefault();
    statusBox.classList.remove("dragging");
    const file = event.dataTransfer && event.dataTransfer.files[0];
    if (!file) return;
    let parsed;
    try {
      parsed = JSON.parse(await file.text());
    } catch (err) {
      fail(file.name, err);
      return;
    }
    show(parsed, file.name);
  });
})();
