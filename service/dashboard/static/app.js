// quaketag dashboard: polls the REST API (CONTRACT §5) and draws tags, drift and provenance.
// No build step, no library: plain DOM and SVG. Options in the page URL:
//   ?poll_s=5    seconds between polls (default 5)
//   ?stale_s=15  the page says STALE when the last good poll is older (default max(15, 3 poll_s))
"use strict";

(() => {
  const params = new URLSearchParams(window.location.search);
  const POLL_S = positive(params.get("poll_s"), 5);
  const STALE_S = positive(params.get("stale_s"), Math.max(15, 3 * POLL_S));
  const FETCH_TIMEOUT_MS = Math.max(POLL_S, 10) * 1000;
  const ID_PATTERN = /^[A-Za-z0-9._-]{1,64}$/;
  const TAG_TEXT = {
    green: "GREEN · INSPECTED",
    yellow: "YELLOW · RESTRICTED USE",
    red: "RED · UNSAFE",
    unknown: "UNKNOWN",
    none: "not assessed",
  };
  const TAG_ORDER = ["red", "yellow", "green", "unknown", "none"];
  const SVG_NS = "http://www.w3.org/2000/svg";

  const state = { buildings: null, events: null, detail: null, lastOk: null, error: null };
  const drawn = {};
  let timer = null;
  let polling = false;
  let pollAgain = false;

  function positive(value, fallback) {
    const x = Number(value);
    return value !== null && Number.isFinite(x) && x > 0 ? x : fallback;
  }

  // ------------------------------------------------------------------ DOM helpers

  function h(tag, attrs, ...children) {
    const el = document.createElement(tag);
    setAttrs(el, attrs);
    append(el, children);
    return el;
  }

  function s(tag, attrs, ...children) {
    const el = document.createElementNS(SVG_NS, tag);
    setAttrs(el, attrs);
    append(el, children);
    return el;
  }

  function setAttrs(el, attrs) {
    for (const [key, value] of Object.entries(attrs || {})) {
      if (value === null || value === undefined || value === false) continue;
      if (key === "text") el.textContent = value;
      else el.setAttribute(key, value === true ? "" : String(value));
    }
  }

  function append(el, children) {
    for (const child of children.flat()) {
      if (child === null || child === undefined || child === false) continue;
      el.append(child instanceof Node ? child : document.createTextNode(String(child)));
    }
  }

  // ------------------------------------------------------------------ formatting

  const tagKey = (tag) => (tag ? tag : "none");

  function tagBadge(tag, big) {
    const key = tagKey(tag);
    return h("span", { class: `tag tag-${key}${big ? " big" : ""}`, "data-tag": key, text: TAG_TEXT[key] || key });
  }

  function pct(x, digits = 2) {
    return x === null || x === undefined ? "unknown" : `${(x * 100).toFixed(digits)} %`;
  }

  const isNum = (v) => typeof v === "number" && Number.isFinite(v);

  // degrees with an optional sd: "212.0° ± 3.1°"
  function deg(value, sd) {
    if (!isNum(value)) return "—";
    return `${value.toFixed(1)}°${isNum(sd) ? ` ± ${sd.toFixed(sd < 1 ? 2 : 1)}°` : ""}`;
  }

  // CONTRACT §3's optional peak_idr_axes: {x, y} along the building's axes, or null
  function axesOf(st) {
    const a = st.peak_idr_axes;
    if (!a || typeof a !== "object") return null;
    const out = { x: isNum(a.x) ? a.x : null, y: isNum(a.y) ? a.y : null };
    return out.x === null && out.y === null ? null : out;
  }

  function mm(x) {
    return x === null || x === undefined ? "n/a" : `${(x * 1000).toFixed(1)} mm`;
  }

  function utc(iso) {
    if (!iso) return "—";
    return iso.replace("T", " ").replace(/(\.\d+)?Z$/, "");
  }

  function timeCell(iso) {
    if (!iso) return "—";
    const [day, time] = utc(iso).split(" ");
    return h("time", { datetime: iso }, day, h("br"), time);
  }

  function clock(ms) {
    return new Date(ms).toISOString().slice(11, 19) + " UTC";
  }

  // ------------------------------------------------------------------ fetching

  async function getJSON(path) {
    const options = { headers: { Accept: "application/json" }, cache: "no-store" };
    if (typeof AbortSignal !== "undefined" && AbortSignal.timeout) {
      options.signal = AbortSignal.timeout(FETCH_TIMEOUT_MS);
    }
    const response = await fetch(path, options);
    if (response.status === 404) return null;
    if (!response.ok) {
      const err = new Error(`${path.split("?")[0]} answered HTTP ${response.status}`);
      err.status = response.status;
      throw err;
    }
    return response.json();
  }

  // A 4xx on one building's assessment is that document's problem, not an unreachable API.
  async function assessmentOf(enc) {
    try {
      return { doc: await getJSON(`v1/buildings/${enc}/assessment?provenance=true`) };
    } catch (err) {
      if (err.status >= 400 && err.status < 500) return { doc: null, error: err.message };
      throw err;
    }
  }

  // Floor displacement histories, stored with the assessment; a failure only hides the plot.
  async function historyOf(enc) {
    try {
      return await getJSON(`v1/buildings/${enc}/assessment/floors`);
    } catch (err) {
      if (err.status >= 400 && err.status < 600) return null;
      throw err;
    }
  }

  function routeBuildingId() {
    const match = window.location.hash.match(/^#\/buildings\/(.+)$/);
    return match ? decodeURIComponent(match[1]) : null;
  }

  async function loadDetail(id) {
    if (!ID_PATTERN.test(id)) return { id, invalid: true };
    const enc = encodeURIComponent(id);
    const [building, assessment, events, history] = await Promise.all([
      getJSON(`v1/buildings/${enc}`),
      assessmentOf(enc),
      getJSON(`v1/events?building_id=${enc}&limit=20`),
      historyOf(enc),
    ]);
    return { id, building, assessment: assessment.doc, assessmentError: assessment.error, events: events || [], history };
  }

  async function poll() {
    if (polling) {
      pollAgain = true; // one poll at a time; a route change asks for another at once
      return;
    }
    polling = true;
    clearTimeout(timer);
    try {
      const id = routeBuildingId();
      const [buildings, events, detail] = await Promise.all([
        getJSON("v1/buildings"),
        getJSON("v1/events?limit=20"),
        id === null ? Promise.resolve(null) : loadDetail(id),
      ]);
      if (buildings === null) throw new Error("v1/buildings answered 404");
      state.buildings = buildings;
      state.events = events || [];
      state.detail = detail;
      state.lastOk = Date.now();
      state.error = null;
    } catch (err) {
      state.error = err && err.name === "TimeoutError" ? "request timed out" : String((err && err.message) || err);
    } finally {
      polling = false;
    }
    render();
    if (pollAgain) {
      pollAgain = false;
      poll();
    } else {
      timer = setTimeout(poll, POLL_S * 1000);
    }
  }

  // ------------------------------------------------------------------ status

  // #status is a live region: it changes only with the state, so a screen reader hears
  // "STALE" once; the age ticks in #status-age, which is not live.
  function renderStatus() {
    const el = document.getElementById("status");
    const ageEl = document.getElementById("status-age");
    const age = state.lastOk === null ? null : Math.round((Date.now() - state.lastOk) / 1000);
    let text;
    let cls;
    if (state.error) {
      cls = "stale";
      text = `STALE · API unreachable (${state.error})`;
    } else if (age === null) {
      cls = "connecting";
      text = "Connecting to the API…";
    } else if (age > STALE_S) {
      cls = "stale";
      text = `STALE · no update for more than ${STALE_S} s`;
    } else {
      cls = "live";
      text = "Live";
    }
    el.className = `status ${cls}`;
    el.dataset.state = cls;
    if (el.textContent !== text) el.textContent = text;
    ageEl.textContent = age === null ? "no data yet" : `last update ${clock(state.lastOk)} (${age} s ago)`;
    document.body.classList.toggle("is-stale", cls === "stale");
  }

  // ------------------------------------------------------------------ overview

  function filters() {
    return {
      tag: document.getElementById("filter-tag").value,
      text: document.getElementById("filter-text").value.trim().toLowerCase(),
    };
  }

  function filtered(rows, f) {
    return rows.filter((row) => {
      if (f.tag && tagKey(row.tag) !== f.tag) return false;
      if (!f.text) return true;
      const b = row.building;
      return [b.building_id, b.name, b.structure_type].some((v) => v && String(v).toLowerCase().includes(f.text));
    });
  }

  function renderOverview() {
    if (state.buildings === null) return;
    const f = filters();
    const selected = routeBuildingId();
    const key = JSON.stringify([state.buildings, f, selected]);
    if (drawn.overview === key) return;
    drawn.overview = key;

    const rows = filtered(state.buildings, f);
    const counts = Object.fromEntries(TAG_ORDER.map((t) => [t, 0]));
    for (const row of rows) counts[tagKey(row.tag)] += 1;
    const parts = TAG_ORDER.map((t) => `${counts[t]} ${t === "none" ? "not assessed" : t}`);
    document.getElementById("counts").textContent =
      `${rows.length} of ${state.buildings.length} buildings shown: ${parts.join(", ")}.`;

    const body = document.querySelector("#buildings tbody");
    body.replaceChildren();
    if (rows.length === 0) {
      const msg = state.buildings.length ? "No building matches the filter." : "No building is registered yet.";
      body.append(h("tr", {}, h("td", { colspan: 6, class: "note", text: msg })));
    }
    for (const row of rows) {
      const b = row.building;
      const key = tagKey(row.tag);
      body.append(
        h(
          "tr",
          {
            class: `row-${key}${b.building_id === selected ? " selected" : ""}`,
            "data-building-id": b.building_id,
            "data-tag": key,
          },
          h("th", { scope: "row" }, h("a", { href: `#/buildings/${encodeURIComponent(b.building_id)}`, text: b.building_id })),
          h("td", { text: b.name || "—" }),
          h("td", { class: "tag-cell" }, tagBadge(row.tag)),
          h("td", { class: "num", text: row.tag ? pct(row.max_peak_idr) : "—" }),
          h("td", {}, timeCell(row.event && row.event.start)),
          h("td", {}, timeCell(row.assessed_at)),
        ),
      );
    }
    renderMap(rows);
  }

  function niceStep(span, target) {
    const raw = span / Math.max(1, target);
    const mag = 10 ** Math.floor(Math.log10(raw));
    for (const m of [1, 2, 2.5, 5, 10]) if (m * mag >= raw) return m * mag;
    return 10 * mag;
  }

  function renderMap(rows) {
    const fig = document.getElementById("map");
    fig.replaceChildren();
    const located = rows.filter((r) => r.building.location);
    const missing = rows.length - located.length;
    if (located.length === 0) {
      fig.append(h("p", { class: "note", text: "No shown building has a location." }));
      return;
    }
    const W = 560;
    const H = 300;
    const pad = 28;
    const lats = located.map((r) => r.building.location.lat);
    const lons = located.map((r) => r.building.location.lon);
    const lat0 = (Math.min(...lats) + Math.max(...lats)) / 2;
    const kx = Math.max(0.05, Math.cos((lat0 * Math.PI) / 180)); // equirectangular, true at lat0
    let spanLon = Math.max(...lons) - Math.min(...lons);
    let spanLat = Math.max(...lats) - Math.min(...lats);
    const minSpan = 0.02; // ~2 km: one building still gets a readable frame
    spanLon = Math.max(spanLon, minSpan / kx);
    spanLat = Math.max(spanLat, minSpan);
    const lonC = (Math.min(...lons) + Math.max(...lons)) / 2;
    const scale = Math.min((W - 2 * pad) / (spanLon * kx * 1.2), (H - 2 * pad) / (spanLat * 1.2));
    const x = (lon) => W / 2 + (lon - lonC) * kx * scale;
    const y = (lat) => H / 2 - (lat - lat0) * scale;

    const svg = s("svg", { viewBox: `0 0 ${W} ${H}`, role: "img", "aria-labelledby": "map-title map-desc" });
    svg.append(
      s("title", { id: "map-title", text: "Map of the buildings, coloured by tag" }),
      s("desc", { id: "map-desc", text: `${located.length} buildings on a longitude/latitude plot (no map tiles).` }),
      s("rect", { class: "land", x: 0.5, y: 0.5, width: W - 1, height: H - 1 }),
    );
    const lonStep = niceStep((W / scale / kx), 5);
    const latStep = niceStep(H / scale, 4);
    const grid = s("g", { class: "graticule axis" });
    const lonMin = lonC - W / 2 / scale / kx;
    const latMin = lat0 - H / 2 / scale;
    for (let lon = Math.ceil(lonMin / lonStep) * lonStep; x(lon) < W; lon += lonStep) {
      grid.append(s("line", { x1: x(lon), x2: x(lon), y1: 0, y2: H, class: "graticule" }));
      grid.append(s("text", { x: x(lon) + 2, y: H - 4, text: `${lon.toFixed(3)}°` }));
    }
    for (let lat = Math.ceil(latMin / latStep) * latStep; y(lat) > 0; lat += latStep) {
      grid.append(s("line", { x1: 0, x2: W, y1: y(lat), y2: y(lat), class: "graticule" }));
      grid.append(s("text", { x: 3, y: y(lat) - 3, text: `${lat.toFixed(3)}°` }));
    }
    svg.append(grid);
    const colours = { green: "var(--green)", yellow: "var(--yellow-fill)", red: "var(--red)", unknown: "var(--unknown)", none: "#ffffff" };
    // the most severe tags are drawn last, on top
    const order = [...located].sort((a, b) => TAG_ORDER.indexOf(tagKey(b.tag)) - TAG_ORDER.indexOf(tagKey(a.tag)));
    for (const row of order) {
      const b = row.building;
      const key = tagKey(row.tag);
      const px = x(b.location.lon);
      const py = y(b.location.lat);
      svg.append(
        s(
          "a",
          { href: `#/buildings/${encodeURIComponent(b.building_id)}`, class: `point tag-${key}`, "data-building-id": b.building_id },
          s("title", { text: `${b.building_id}${b.name ? ` (${b.name})` : ""}: ${TAG_TEXT[key]}` }),
          s("circle", { cx: px, cy: py, r: 7, fill: colours[key] }),
          s("text", { x: px + 10, y: py + 4, text: `${b.building_id} · ${key === "none" ? "not assessed" : key}` }),
        ),
      );
    }
    fig.append(svg);
    if (missing > 0) fig.append(h("figcaption", { class: "note", text: `${missing} shown building(s) have no location and are not on the map.` }));
  }

  // ------------------------------------------------------------------ detail

  function renderDetail() {
    const panel = document.getElementById("detail");
    const id = routeBuildingId();
    const key = JSON.stringify([id, id === null ? state.events : state.detail]);
    if (drawn.detail === key) return;
    if (id !== null && (state.detail === null || state.detail.id !== id)) {
      panel.replaceChildren(h("p", { class: "note", text: `Loading building ${id}…` }));
      return;
    }
    drawn.detail = key;
    if (id === null) {
      panel.replaceChildren(
        h("h2", { text: "Recent events" }),
        h("p", { class: "note", text: "Select a building in the table or on the map for its drift profile and phones." }),
        eventsTable(state.events || [], true),
      );
      return;
    }
    const d = state.detail;
    if (d.invalid || d.building === null) {
      panel.replaceChildren(h("h2", { text: `Building ${id}` }), h("p", { class: "warn", text: "No such building is registered." }));
      return;
    }
    panel.replaceChildren(...buildingView(d));
  }

  function buildingView(d) {
    const b = d.building.building;
    const a = d.assessment;
    const title = h("h2", { id: "building-heading" }, `Building ${b.building_id}${b.name ? ` · ${b.name}` : ""} `, tagBadge(a ? a.tag : d.building.tag, true));
    if (!a) {
      const why = d.assessmentError
        ? h("p", { class: "warn", text: `The latest assessment could not be read: ${d.assessmentError}.` })
        : h("p", { class: "note", text: "Not assessed yet: no event has been detected and assessed for this building." });
      return [title, why, h("h3", { text: "Events" }), eventsTable(d.events, false)];
    }
    const prov = a.provenance || {};
    const limitsTable = prov.config && prov.config.tag && prov.config.tag.limits;
    const limits = limitsTable ? limitsTable[b.structure_type] : null;
    const summary = h(
      "dl",
      { class: "summary" },
      item("Max peak drift", pct(a.max_peak_idr)),
      item("Event (UTC)", a.event ? `${utc(a.event.start)} – ${utc(a.event.end).slice(11)}` : "—"),
      item("Assessed (UTC)", utc(d.building.assessed_at)),
      item("Structure", b.structure_type),
      item("Limits", limits ? `yellow ${pct(limits.yellow, 1)}, red ${pct(limits.red, 1)}` : "unknown"),
    );
    const out = [title, summary];
    if (prov.tag_reason) out.push(h("p", { class: "note", id: "tag-reason", text: `Why: ${prov.tag_reason}` }));
    const orientation = prov.orientation && typeof prov.orientation === "object" ? prov.orientation : null;
    const withAxes = a.stories.some((st) => axesOf(st) !== null);
    const driftCaption = withAxes
      ? h(
          "figcaption",
          {},
          "Story peak drift over height: the peak length of the horizontal drift vector (line) with its 90 % band, and its peaks along the building's axes: ",
          h("span", { class: "swatch axis-x", "aria-hidden": "true" }),
          " x (upper bar), ",
          h("span", { class: "swatch axis-y", "aria-hidden": "true" }),
          " y (lower bar). Dashed lines are the tag limits.",
        )
      : h("figcaption", { text: "Story peak drift over height: the peak length of the horizontal drift vector, with its 90 % band; dashed lines are the tag limits." });
    out.push(
      h(
        "div",
        { class: "plots" },
        h("figure", { class: "plot" }, driftProfile(a.stories, b.story_heights_m, limits), driftCaption),
        h("figure", { class: "plot" }, displacementProfile(a.floors, b.story_heights_m), h("figcaption", { text: "Peak horizontal displacement of each floor during the event." })),
      ),
      frameNote(orientation, withAxes),
      d.history
        ? h("figure", { class: "plot wide" }, displacementHistory(d.history), h("figcaption", { text: "Floor displacement over the shaking window (the chain's step 6; dashed: floors interpolated over height)." }))
        : h("p", { class: "note", id: "history-note", text: "Displacement history over time: not available for this assessment (no stored data in its window)." }),
      h("h3", { text: "Stories" }),
      storiesTable(a.stories, withAxes),
      h("h3", { text: "Floors and phones" }),
      floorsTable(a.floors, prov.floors || []),
      h("h3", { text: "Phones: heading, tilt, used or masked, and why" }),
      headingNote(orientation, prov.phones || []),
      phonesTable(prov.phones || [], prov.unreadable || [], orientation),
      h("h3", { text: "Events" }),
      eventsTable(d.events, false),
      h(
        "p",
        { class: "note" },
        "Exports: ",
        h("a", { href: `v1/exports/events.quakeml?building_id=${encodeURIComponent(b.building_id)}`, text: "QuakeML" }),
        " · ",
        h("a", { href: `v1/buildings/${encodeURIComponent(b.building_id)}/export.mseed`, text: "miniSEED" }),
        " · ",
        h("a", { href: `v1/buildings/${encodeURIComponent(b.building_id)}/export.stationxml`, text: "StationXML" }),
        " · ",
        h("a", { href: `v1/buildings/${encodeURIComponent(b.building_id)}/assessment?provenance=true`, text: "assessment JSON" }),
      ),
    );
    return out;
  }

  function item(label, value) {
    return h("div", {}, h("dt", { text: label }), h("dd", { text: value }));
  }

  // Which horizontal frame the drifts and headings are in (provenance.orientation).
  function frameNote(orientation, withAxes) {
    let text;
    let frame = "none";
    if (orientation === null) {
      text = withAxes
        ? "Drift: the peak length of the horizontal drift vector, and its peaks along the building's x and y axes."
        : "Drift: the peak length of the story drift; this assessment names no horizontal frame (phones taken as aligned with the building's x axis).";
    } else if (orientation.frame === "building-axes") {
      frame = "building-axes";
      const sd = isNum(orientation.frame_sd_deg) ? ` (frame known to ± ${orientation.frame_sd_deg.toFixed(1)}°)` : "";
      text = `Frame: the building's axes${sd}. Drift: the peak length of the horizontal drift vector${withAxes ? ", and its peaks along the building's x and y axes" : ""}.`;
    } else if (orientation.frame === "reference-phone") {
      frame = "reference-phone";
      const ref = orientation.reference_device ? `phone ${orientation.reference_device}` : "a reference phone";
      const why = orientation.frame_reason ? ` (${orientation.frame_reason})` : "";
      text = `Frame: the x axis of ${ref}; the building's axes are not known${why}. Drift: the peak length of the horizontal drift vector only, no per-axis peaks.`;
    } else {
      frame = "other";
      text = `Frame: ${orientation.frame === undefined ? "not named" : orientation.frame}. Drift: the peak length of the horizontal drift vector.`;
    }
    if (orientation !== null && isNum(orientation.first_mode_hz)) text += ` First mode: ${orientation.first_mode_hz.toFixed(2)} Hz.`;
    return h("p", { class: "note", id: "frame-note", "data-frame": frame, text });
  }

  function headingNote(orientation, phones) {
    const any = phones.some((p) => "heading_deg" in p || "tilt_deg" in p);
    let text;
    if (orientation && orientation.frame === "reference-phone") {
      const ref = orientation.reference_device ? `phone ${orientation.reference_device}` : "the reference phone";
      text = `Headings are relative to ${ref}: the angle of each phone's x axis from that phone's x axis, counterclockwise seen from above (the building's axes are not known).`;
    } else if (orientation && orientation.frame === "building-axes") {
      text = "Headings: the angle of each phone's x axis from the building's x axis, counterclockwise seen from above. Tilt: the phone's angle from lying level.";
    } else if (any) {
      text = "Headings: the angle of each phone's x axis in the assessment's frame, counterclockwise seen from above.";
    } else {
      text = "Headings and tilts were not estimated in this assessment.";
    }
    return h("p", { class: "note", id: "heading-note", text });
  }

  function elevations(heights) {
    const e = [0];
    for (const height of heights) e.push(e[e.length - 1] + height);
    return e;
  }

  function driftProfile(stories, heights, limits) {
    const W = 480;
    const H = 380;
    const m = { l: 74, r: 18, t: 26, b: 46 };
    const iw = W - m.l - m.r;
    const ih = H - m.t - m.b;
    const elev = elevations(heights);
    const top = elev[elev.length - 1];
    const values = stories
      .flatMap((st) => {
        const ax = axesOf(st);
        return [st.peak_idr, st.peak_idr_high, ax && ax.x, ax && ax.y];
      })
      .filter(isNum);
    const biggest = values.length ? Math.max(...values) : 0;
    // up to the yellow limit at least; the red limit is drawn when it is in range, else named
    const xmax = limits ? Math.max(biggest * 1.25, limits.yellow * 1.3) : Math.max(biggest * 1.25, 0.005);
    const x = (v) => m.l + (Math.min(v, xmax) / xmax) * iw;
    const y = (e) => m.t + (1 - e / top) * ih;

    const svg = s("svg", { id: "drift-profile", viewBox: `0 0 ${W} ${H}`, role: "img", "aria-labelledby": "drift-title drift-desc", "data-stories": stories.length });
    const known = stories.filter((st) => st.peak_idr !== null && st.peak_idr !== undefined);
    svg.append(
      s("title", { id: "drift-title", text: "Story drift profile: peak of the horizontal drift vector" }),
      s("desc", { id: "drift-desc", text: stories.map((st) => `story ${st.story}: ${pct(st.peak_idr)}${axesText(st)} (${st.source})`).join("; ") }),
      s("defs", {}, s("pattern", { id: "hatch", width: 6, height: 6, patternUnits: "userSpaceOnUse", patternTransform: "rotate(45)" }, s("rect", { width: 6, height: 6, fill: "#eaeef2" }), s("line", { x1: 0, y1: 0, x2: 0, y2: 6, stroke: "#8c959f", "stroke-width": 2 }))),
    );
    if (limits) {
      svg.append(
        s("rect", { class: "zone-green", x: x(0), y: m.t, width: x(limits.yellow) - x(0), height: ih }),
        s("rect", { class: "zone-yellow", x: x(limits.yellow), y: m.t, width: x(limits.red) - x(limits.yellow), height: ih }),
      );
      if (limits.red < xmax) svg.append(s("rect", { class: "zone-red", x: x(limits.red), y: m.t, width: x(xmax) - x(limits.red), height: ih }));
    }
    const axis = s("g", { class: "axis" });
    for (let k = 0; k < elev.length; k++) {
      axis.append(
        s("line", { class: "floor-line", x1: m.l, x2: m.l + iw, y1: y(elev[k]), y2: y(elev[k]) }),
        s("text", { x: m.l - 6, y: y(elev[k]) + 4, "text-anchor": "end", text: `F${k} · ${elev[k].toFixed(1)} m` }),
      );
    }
    const step = niceStep(xmax * 100, 5) / 100;
    for (let v = 0; v <= xmax + 1e-12; v += step) {
      axis.append(
        s("line", { x1: x(v), x2: x(v), y1: m.t + ih, y2: m.t + ih + 5 }),
        s("text", { x: x(v), y: m.t + ih + 17, "text-anchor": "middle", text: `${+(v * 100).toFixed(2)}` }),
      );
    }
    axis.append(
      s("line", { x1: m.l, x2: m.l + iw, y1: m.t + ih, y2: m.t + ih }),
      s("line", { x1: m.l, x2: m.l, y1: m.t, y2: m.t + ih }),
      s("text", { x: m.l + iw / 2, y: H - 8, "text-anchor": "middle", text: "peak interstory drift ratio, vector length (%)" }),
    );
    svg.append(axis);
    if (limits) {
      for (const [name, value] of [["yellow", limits.yellow], ["red", limits.red]]) {
        const mark = s("g", { class: `limit-mark ${name}`, "data-limit": name });
        if (value <= xmax) {
          mark.append(
            s("line", { class: `limit ${name}`, x1: x(value), x2: x(value), y1: m.t, y2: m.t + ih }),
            s("text", { x: x(value), y: m.t - 8, "text-anchor": "middle", text: `${name} ${pct(value, 1)}` }),
          );
        } else {
          mark.append(s("text", { x: m.l + iw - 4, y: m.t + 14, "text-anchor": "end", text: `red ${pct(value, 1)} →` }));
        }
        svg.append(mark);
      }
    }
    const stepPoints = [];
    for (const st of stories) {
      const y0 = y(elev[st.story - 1]);
      const y1 = y(elev[st.story]);
      const g = s("g", { class: "story", "data-story": st.story, "data-source": st.source });
      if (st.peak_idr === null || st.peak_idr === undefined) {
        g.append(
          s("title", { text: `story ${st.story}: unknown (no usable data)` }),
          s("rect", { class: "unknown-fill", x: m.l, y: y1, width: iw, height: y0 - y1 }),
          s("text", { x: m.l + iw / 2, y: (y0 + y1) / 2 + 4, "text-anchor": "middle", text: `story ${st.story}: unknown` }),
        );
      } else {
        const band = st.peak_idr_low !== null && st.peak_idr_low !== undefined && st.peak_idr_high !== null && st.peak_idr_high !== undefined;
        g.append(s("title", { text: `story ${st.story}: vector peak ${pct(st.peak_idr)}${band ? ` (90 % band ${pct(st.peak_idr_low)} to ${pct(st.peak_idr_high)})` : ""}${axesText(st)}, ${st.source}` }));
        const ax = axesOf(st);
        if (ax) {
          // bars from zero: x in the story's upper part, y in its lower part
          const hgt = y0 - y1;
          for (const [name, value, top] of [["x", ax.x, 0.18], ["y", ax.y, 0.56]]) {
            if (value === null) continue;
            g.append(s("rect", { class: `axis-bar axis-${name}`, "data-axis": name, "data-value": value, x: m.l, y: y1 + top * hgt, width: Math.max(1, x(value) - m.l), height: 0.26 * hgt }));
          }
        }
        if (band) g.append(s("rect", { class: "band", x: x(st.peak_idr_low), y: y1, width: Math.max(1, x(st.peak_idr_high) - x(st.peak_idr_low)), height: y0 - y1 }));
        g.append(s("line", { class: "peak", x1: x(st.peak_idr), x2: x(st.peak_idr), y1: y0, y2: y1 }));
        stepPoints.push([x(st.peak_idr), y0], [x(st.peak_idr), y1]);
      }
      svg.append(g);
    }
    if (known.length > 1) svg.append(s("polyline", { class: "profile", points: stepPoints.map((p) => p.join(",")).join(" ") }));
    return svg;
  }

  function axesText(st) {
    const ax = axesOf(st);
    if (!ax) return "";
    return `; along the axes x ${ax.x === null ? "n/a" : pct(ax.x)}, y ${ax.y === null ? "n/a" : pct(ax.y)}`;
  }

  function displacementProfile(floors, heights) {
    const W = 320;
    const H = 380;
    const m = { l: 44, r: 16, t: 26, b: 46 };
    const iw = W - m.l - m.r;
    const ih = H - m.t - m.b;
    const elev = elevations(heights);
    const top = elev[elev.length - 1];
    const values = floors.map((f) => f.peak_displacement_m).filter((v) => v !== null && v !== undefined);
    const xmax = Math.max(values.length ? Math.max(...values) * 1.15 : 0, 0.001);
    const x = (v) => m.l + (v / xmax) * iw;
    const y = (e) => m.t + (1 - e / top) * ih;
    const svg = s("svg", { id: "floor-displacement", viewBox: `0 0 ${W} ${H}`, role: "img", "aria-labelledby": "disp-title" });
    svg.append(s("title", { id: "disp-title", text: "Peak floor displacement over height" }));
    const axis = s("g", { class: "axis" });
    for (let k = 0; k < elev.length; k++) {
      axis.append(
        s("line", { class: "floor-line", x1: m.l, x2: m.l + iw, y1: y(elev[k]), y2: y(elev[k]) }),
        s("text", { x: m.l - 6, y: y(elev[k]) + 4, "text-anchor": "end", text: `F${k}` }),
      );
    }
    const step = niceStep(xmax * 1000, 4) / 1000;
    for (let v = 0; v <= xmax + 1e-12; v += step) {
      axis.append(
        s("line", { x1: x(v), x2: x(v), y1: m.t + ih, y2: m.t + ih + 5 }),
        s("text", { x: x(v), y: m.t + ih + 17, "text-anchor": "middle", text: `${+(v * 1000).toFixed(1)}` }),
      );
    }
    axis.append(
      s("line", { x1: m.l, x2: m.l + iw, y1: m.t + ih, y2: m.t + ih }),
      s("line", { x1: m.l, x2: m.l, y1: m.t, y2: m.t + ih }),
      s("text", { x: m.l + iw / 2, y: H - 8, "text-anchor": "middle", text: "peak displacement (mm)" }),
    );
    svg.append(axis);
    const pts = floors.filter((f) => f.peak_displacement_m !== null && f.peak_displacement_m !== undefined);
    if (pts.length > 1) svg.append(s("polyline", { class: "disp-line", points: pts.map((f) => `${x(f.peak_displacement_m)},${y(elev[f.floor])}`).join(" ") }));
    for (const f of floors) {
      const g = s("g", { class: "floor", "data-floor": f.floor });
      if (f.peak_displacement_m === null || f.peak_displacement_m === undefined) {
        g.append(s("text", { x: m.l + 4, y: y(elev[f.floor]) - 4, class: "note", text: `floor ${f.floor}: n/a` }));
      } else {
        g.append(s("title", { text: `floor ${f.floor}: ${mm(f.peak_displacement_m)}` }), s("circle", { cx: x(f.peak_displacement_m), cy: y(elev[f.floor]), r: 5 }));
      }
      svg.append(g);
    }
    return svg;
  }

  function displacementHistory(hist) {
    const W = 660;
    const H = 260;
    const m = { l: 52, r: 80, t: 14, b: 36 };
    const iw = W - m.l - m.r;
    const ih = H - m.t - m.b;
    const n = Math.max(...hist.floors.map((f) => f.displacement_m.length), 2);
    const dur = (n - 1) / hist.sampling_rate_hz;
    let ymax = 0.001;
    for (const f of hist.floors) for (const v of f.displacement_m) if (v !== null) ymax = Math.max(ymax, Math.abs(v));
    ymax *= 1.1;
    const x = (k) => m.l + (k / (n - 1)) * iw;
    const y = (v) => m.t + (0.5 - v / (2 * ymax)) * ih;
    const svg = s("svg", { id: "displacement-history", viewBox: `0 0 ${W} ${H}`, role: "img", "aria-labelledby": "hist-title" });
    svg.append(s("title", { id: "hist-title", text: "Floor displacement histories" }));
    const axis = s("g", { class: "axis" });
    axis.append(
      s("line", { x1: m.l, x2: m.l + iw, y1: y(0), y2: y(0) }),
      s("line", { x1: m.l, x2: m.l, y1: m.t, y2: m.t + ih }),
      s("text", { x: m.l - 6, y: y(ymax / 1.1) + 4, "text-anchor": "end", text: `${+(ymax / 1.1 * 1000).toFixed(0)} mm` }),
      s("text", { x: m.l - 6, y: y(-ymax / 1.1) + 4, "text-anchor": "end", text: `-${+(ymax / 1.1 * 1000).toFixed(0)}` }),
      s("text", { x: m.l + iw / 2, y: H - 6, "text-anchor": "middle", text: `time (s) from ${utc(hist.starttime)}` }),
    );
    const step = niceStep(dur, 6);
    for (let t = 0; t <= dur + 1e-9; t += step) {
      const px = m.l + (t / dur) * iw;
      axis.append(s("line", { x1: px, x2: px, y1: m.t + ih, y2: m.t + ih + 4 }), s("text", { x: px, y: m.t + ih + 16, "text-anchor": "middle", text: `${+t.toFixed(1)}` }));
    }
    svg.append(axis);
    const top = Math.max(...hist.floors.map((f) => f.floor), 1);
    for (const f of hist.floors) {
      const pts = [];
      f.displacement_m.forEach((v, k) => { if (v !== null) pts.push(`${x(k).toFixed(1)},${y(v).toFixed(1)}`); });
      if (pts.length < 2) continue;
      const hue = Math.round(220 - (200 * f.floor) / top);
      const g = s("g", { class: `history-floor ${f.source}`, "data-floor": f.floor });
      g.append(
        s("title", { text: `floor ${f.floor} (${f.source})` }),
        s("polyline", { points: pts.join(" "), stroke: `hsl(${hue},70%,40%)`, "stroke-dasharray": f.source === "measured" ? "" : "4 3" }),
        s("text", { x: m.l + iw + 6, y: m.t + 12 + 14 * (top - f.floor), fill: `hsl(${hue},70%,35%)`, text: `F${f.floor}${f.source === "measured" ? "" : " (interp.)"}` }),
      );
      svg.append(g);
    }
    return svg;
  }

  function table(id, caption, head, rows) {
    return h(
      "div",
      { class: "table-wrap" },
      h(
        "table",
        { class: "data", id },
        h("caption", { class: "visually-hidden", text: caption }),
        h("thead", {}, h("tr", {}, head.map((c) => h("th", { scope: "col", class: c.num ? "num" : null, text: c.label || c })))),
        h("tbody", {}, rows),
      ),
    );
  }

  function storiesTable(stories, withAxes) {
    const head = ["Story", { label: "Peak drift (vector)", num: true }, { label: "90 % band", num: true }];
    if (withAxes) head.push({ label: "Along x", num: true }, { label: "Along y", num: true });
    head.push("Source");
    return table(
      "stories",
      "Story peak drifts: the peak length of the horizontal drift vector, and along the building's axes where known",
      head,
      stories.map((st) => {
        const ax = axesOf(st);
        return h(
          "tr",
          { "data-story": st.story },
          h("th", { scope: "row", text: st.story }),
          h("td", { class: "num", text: pct(st.peak_idr) }),
          h("td", { class: "num", text: st.peak_idr_low !== undefined && st.peak_idr_low !== null ? `${pct(st.peak_idr_low)} – ${pct(st.peak_idr_high)}` : "—" }),
          withAxes ? h("td", { class: "num axis-x", text: ax && ax.x !== null ? pct(ax.x) : "—" }) : null,
          withAxes ? h("td", { class: "num axis-y", text: ax && ax.y !== null ? pct(ax.y) : "—" }) : null,
          h("td", { text: st.source }),
        );
      }),
    );
  }

  function floorsTable(floors, coverage) {
    const status = Object.fromEntries(coverage.map((c) => [c.floor, c.status]));
    return table(
      "floors",
      "Floors: peak displacement and phones",
      ["Floor", { label: "Peak displacement", num: true }, "Coverage", "Phones used", "Phones rejected"],
      floors.map((f) =>
        h(
          "tr",
          { "data-floor": f.floor },
          h("th", { scope: "row", text: f.floor }),
          h("td", { class: "num", text: mm(f.peak_displacement_m) }),
          h("td", { text: status[f.floor] || "—" }),
          h("td", { text: f.devices_used.length ? f.devices_used.join(", ") : "none" }),
          h("td", { text: f.devices_rejected.length ? f.devices_rejected.map((r) => `${r.device_id} (${r.reason})`).join(", ") : "none" }),
        ),
      ),
    );
  }

  // "—" where the assessment has no orientation for the phone, "undetermined" where it
  // estimated the tilt but could not give the heading
  function headingCell(p, orientation) {
    if (!("heading_deg" in p) && !("tilt_deg" in p)) return { text: "—" };
    if (!isNum(p.heading_deg)) return { text: "undetermined", class: "undetermined" };
    const ref = orientation && orientation.frame === "reference-phone" && orientation.reference_device === p.device_id;
    return { text: `${deg(p.heading_deg, p.heading_sd_deg)}${ref ? " (reference)" : ""}`, class: ref ? "reference" : null };
  }

  function phonesTable(phones, unreadable, orientation) {
    const headingLabel = orientation && orientation.frame === "reference-phone" ? "Heading (rel. to reference)" : orientation && orientation.frame === "building-axes" ? "Heading (building axes)" : "Heading";
    const rows = phones.map((p) => {
      const heading = headingCell(p, orientation);
      return h(
        "tr",
        { "data-device-id": p.device_id, class: p.used ? "used" : "masked", "data-heading-source": p.heading_source || null },
        h("th", { scope: "row", text: p.device_id }),
        h("td", { text: p.floor }),
        h("td", { text: p.model || "—" }),
        h("td", { class: `num heading${heading.class ? ` ${heading.class}` : ""}`, text: heading.text }),
        h("td", { class: "num tilt", text: deg(p.tilt_deg, p.tilt_sd_deg) }),
        h("td", { class: "heading-source", text: p.heading_source || "—" }),
        h("td", { text: p.used ? "used" : "masked" }),
        h("td", { text: p.reason || (p.used ? "—" : "unknown") }),
        h("td", { class: "num", text: p.slip ? pct(p.slip.slip_fraction, 1) : "—" }),
        h("td", { class: "num", text: p.clock_offset_s !== undefined && p.clock_offset_s !== null ? `${(p.clock_offset_s * 1000).toFixed(1)} ms${p.clock_trusted === false ? " (untrusted)" : ""}` : "—" }),
        h("td", { class: "num", text: p.usable_fraction_in_window !== undefined ? pct(p.usable_fraction_in_window, 1) : "—" }),
      );
    });
    const head = ["Phone", "Floor", "Model", { label: headingLabel, num: true }, { label: "Tilt", num: true }, "Heading from", "Status", "Reason", { label: "Sliding", num: true }, { label: "Clock offset", num: true }, { label: "Usable in window", num: true }];
    for (const u of unreadable) {
      rows.push(h("tr", { "data-device-id": u.stem, class: "masked" }, h("th", { scope: "row", text: u.stem }), h("td", { text: "—" }), h("td", { text: "—" }), h("td", {}), h("td", {}), h("td", {}), h("td", { text: "masked" }), h("td", { text: `unreadable: ${u.reason}` }), h("td", {}), h("td", {}), h("td", {})));
    }
    if (rows.length === 0) rows.push(h("tr", {}, h("td", { colspan: head.length, class: "note", text: "No per-phone provenance in this assessment." })));
    return table("phones", "Phones: heading and tilt, used or masked, and why", head, rows);
  }

  function eventsTable(events, withBuilding) {
    const head = [...(withBuilding ? ["Building"] : []), "Start (UTC)", "End (UTC)", "Status"];
    const rows = events.map((e) =>
      h(
        "tr",
        { "data-event-id": e.id },
        withBuilding ? h("th", { scope: "row" }, h("a", { href: `#/buildings/${encodeURIComponent(e.building_id)}`, text: e.building_id })) : null,
        h("td", { text: utc(e.start) }),
        h("td", { text: e.end ? utc(e.end) : "open" }),
        h("td", { text: e.status }),
      ),
    );
    if (rows.length === 0) rows.push(h("tr", {}, h("td", { colspan: head.length, class: "note", text: "No event detected." })));
    return table("events", "Detected events", head, rows);
  }

  // ------------------------------------------------------------------ wiring

  function render() {
    renderStatus();
    renderOverview();
    renderDetail();
  }

  function start() {
    document.getElementById("footer-config").textContent =
      `Polling every ${POLL_S} s; the page says STALE after ${STALE_S} s without a good answer (set ?poll_s=&stale_s= in the address).`;
    document.getElementById("filter-tag").addEventListener("change", render);
    document.getElementById("filter-text").addEventListener("input", render);
    document.getElementById("filters").addEventListener("submit", (ev) => ev.preventDefault());
    window.addEventListener("hashchange", () => {
      drawn.detail = null;
      render();
      poll();
    });
    setInterval(renderStatus, 1000);
    poll();
  }

  start();
})();
