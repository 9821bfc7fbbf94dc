// volsurf dataset browser. Plain JS, no libraries, no network: it runs from file://.
// Data files are scripts calling VOLSURF_DATA(kind, key, payload); they are loaded on demand
// by inserting <script> tags (fetch() of local files is refused under file://).
"use strict";

const V = {
  summary: null,
  rows: [],
  chunksLoaded: 0,
  assets: new Map(),
  pending: new Map(),
  filtered: [],
  page: 0,
  sort: { key: "id", desc: false },
  marks: {},
  storeKey: null,
};

window.VOLSURF_DATA = function (kind, key, data) {
  const id = kind + ":" + key;
  const p = V.pending.get(id);
  if (p) {
    V.pending.delete(id);
    p(data);
  }
};

function loadData(src, kind, key) {
  return new Promise((resolve, reject) => {
    V.pending.set(kind + ":" + key, resolve);
    const s = document.createElement("script");
    s.src = src;
    s.onload = () => s.remove();
    s.onerror = () => {
      V.pending.delete(kind + ":" + key);
      s.remove();
      reject(new Error("cannot load " + src));
    };
    document.head.appendChild(s);
  });
}

const $ = (sel) => document.querySelector(sel);
function el(tag, attrs, ...kids) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (v === null || v === undefined || v === false) continue;
    if (k === "class") e.className = v;
    else if (k === "text") e.textContent = v;
    else if (k.startsWith("on")) e.addEventListener(k.slice(2), v);
    else e.setAttribute(k, v === true ? "" : v);
  }
  for (const kid of kids) if (kid !== null && kid !== undefined) e.append(kid);
  return e;
}
function fmt(v) {
  if (v === null || v === undefined) return "";
  if (typeof v === "number") {
    if (Number.isInteger(v)) return String(v);
    const a = Math.abs(v);
    return a !== 0 && (a < 1e-3 || a >= 1e5) ? v.toExponential(3) : String(+v.toPrecision(4));
  }
  if (typeof v === "boolean") return v ? "true" : "false";
  if (Array.isArray(v))
    return v.length > 16
      ? "[" + v.slice(0, 16).map(fmt).join(", ") + ", … (" + v.length + ")]"
      : "[" + v.map(fmt).join(", ") + "]";
  if (typeof v === "object") return JSON.stringify(v);
  return String(v);
}
const pct = (v) => (v === null || v === undefined ? "" : (100 * v).toFixed(v < 0.01 ? 3 : 2) + "%");

// ------------------------------------------------------------------ QA marks
function loadMarks() {
  const qa = V.summary.qa;
  V.marks = {};
  if (qa && qa.marks)
    for (const [a, m] of Object.entries(qa.marks)) V.marks[a] = { exclude: !!m.exclude, note: m.note || "" };
  V.storeKey = "volsurf-qa:" + V.summary.domain + ":" + V.summary.root;
  try {
    // marks made on this page since the card was written win over the card's qa.json
    const saved = JSON.parse(localStorage.getItem(V.storeKey) || "null");
    if (saved && saved.marks && saved.at > Date.parse(V.summary.generated_at)) V.marks = saved.marks;
  } catch (e) {
    /* no storage here: marks live until the page closes */
  }
}
function storeMarks(changed) {
  if (changed) {
    try {
      localStorage.setItem(V.storeKey, JSON.stringify({ marks: V.marks, at: Date.now() }));
    } catch (e) {
      /* see loadMarks */
    }
  }
  const n = Object.values(V.marks).filter((m) => m.exclude).length;
  $("#qa-count").textContent = n + " marked";
  $("#qa-count").dataset.count = n;
}
function setMark(id, exclude, note) {
  const m = V.marks[id] || { exclude: false, note: "" };
  if (exclude !== null) m.exclude = exclude;
  if (note !== null) m.note = note;
  if (!m.exclude && !m.note) delete V.marks[id];
  else V.marks[id] = m;
  storeMarks(true);
}
function qaJson() {
  return (
    JSON.stringify(
      {
        format: "volsurf-qa",
        version: 1,
        domain: V.summary.domain,
        saved_at: new Date().toISOString(),
        marks: V.marks,
      },
      null,
      1,
    ) + "\n"
  );
}
function downloadQa() {
  const url = URL.createObjectURL(new Blob([qaJson()], { type: "application/json" }));
  const a = el("a", { href: url, download: "qa.json" });
  document.body.append(a);
  a.click();
  a.remove();
  setTimeout(() => URL.revokeObjectURL(url), 10000);
}
async function saveQaToFolder() {
  if (!window.showSaveFilePicker) {
    downloadQa();
    return;
  }
  try {
    const h = await window.showSaveFilePicker({
      suggestedName: "qa.json",
      types: [{ description: "volsurf QA marks", accept: { "application/json": [".json"] } }],
    });
    const w = await h.createWritable();
    await w.write(qaJson());
    await w.close();
  } catch (e) {
    if (e.name !== "AbortError") downloadQa();
  }
}

// ------------------------------------------------------------------ grid
function colIndex() {
  const o = {};
  V.summary.columns.forEach((c, i) => (o[c.key] = i));
  return o;
}
function toRows(chunk) {
  const keys = V.summary.columns.map((c) => c.key);
  return chunk.map((arr) => {
    const r = {};
    keys.forEach((k, i) => (r[k] = arr[i]));
    return r;
  });
}
function badge(status) {
  return el("span", { class: "badge s-" + status, text: status });
}
function dots(stages) {
  const d = el("span", { class: "dots" });
  (stages || []).forEach(([s, reason], i) =>
    d.append(
      el("span", {
        class: "d-" + s,
        title:
          V.summary.stages[i] +
          ": " +
          ({ o: "ok", r: "rejected", f: "failed", "-": "no row" }[s] || s) +
          (reason ? " (" + reason + ")" : ""),
      }),
    ),
  );
  return d;
}

function applyFilters() {
  const text = $("#f-text").value.trim().toLowerCase();
  const status = $("#f-status").value,
    reason = $("#f-reason").value,
    family = $("#f-family").value;
  const sat = $("#f-saturated").checked,
    qa = $("#f-qa").value;
  V.filtered = V.rows.filter((r) => {
    if (text && !(r.id.includes(text) || String(r.label).toLowerCase().includes(text))) return false;
    if (status && r.status !== status) return false;
    if (reason && (r.status === "ok" || r.stage + ": " + (r.reason || r.status) !== reason)) return false;
    if (family && r.family !== family) return false;
    if (sat && !(r.saturated > 0)) return false;
    const ex = !!(V.marks[r.id] && V.marks[r.id].exclude);
    if (qa === "excluded" && !ex) return false;
    if (qa === "kept" && ex) return false;
    return true;
  });
  sortRows();
  V.page = 0;
  drawGrid();
}
function sortRows() {
  const { key, desc } = V.sort;
  const col = V.summary.columns.find((c) => c.key === key);
  const num = col && col.kind === "num";
  V.filtered.sort((a, b) => {
    const x = a[key],
      y = b[key];
    if (x === null || x === undefined) return y === null || y === undefined ? cmpId(a, b) : 1; // missing last
    if (y === null || y === undefined) return -1;
    const c = num ? x - y : String(x).localeCompare(String(y));
    return (desc ? -c : c) || cmpId(a, b);
  });
}
const cmpId = (a, b) => (a.id < b.id ? -1 : a.id > b.id ? 1 : 0);

const HELP = {
  xerr: "cross-check error |V_ray - V| / V (metrics)",
  sheet: "sheet area share (watertight)",
  bad: "views empty, clipped or black (render)",
  saturated: "views with more than render.saturated_flag_share of the mask white",
  stage: "the first stage that is not ok",
  stages: "status at every stage: ok, rejected, failed, no row",
};
const SHOWN = [
  "thumb",
  "id",
  "label",
  "family",
  "domain",
  "status",
  "stage",
  "reason",
  "volume",
  "area",
  "xerr",
  "tier",
  "sheet",
  "views",
  "bad",
  "saturated",
  "stages",
];
function drawHead() {
  const tr = el("tr");
  for (const key of SHOWN) {
    const c = V.summary.columns.find((x) => x.key === key);
    const th = el("th", { text: c ? c.title : key, "data-key": key, title: HELP[key] || null });
    if (key !== "thumb" && key !== "stages")
      th.addEventListener("click", () => {
        V.sort = { key, desc: V.sort.key === key ? !V.sort.desc : false };
        sortRows();
        V.page = 0;
        drawGrid();
      });
    tr.append(th);
  }
  tr.append(el("th", { text: "QA: exclude / note" }));
  $("#grid thead").replaceChildren(tr);
}
function drawGrid() {
  const ps = V.summary.page_size,
    n = V.filtered.length,
    pages = Math.max(1, Math.ceil(n / ps));
  V.page = Math.min(V.page, pages - 1);
  const rows = V.filtered.slice(V.page * ps, (V.page + 1) * ps);
  const body = document.createDocumentFragment();
  for (const r of rows) {
    const mark = V.marks[r.id] || {};
    const tr = el("tr", { "data-id": r.id, class: mark.exclude ? "excluded" : null });
    for (const key of SHOWN) {
      let td;
      if (key === "thumb")
        td = el(
          "td",
          {},
          r.thumb
            ? el("img", { class: "thumb", loading: "lazy", src: r.thumb, alt: r.id })
            : el("div", { class: "nothumb", text: "no picture" }),
        );
      else if (key === "id")
        td = el(
          "td",
          {},
          el("a", { href: "#/asset/" + r.id, class: "asset-link", title: r.id, text: r.id.slice(0, 10) }),
        );
      else if (key === "status") td = el("td", {}, badge(r.status));
      else if (key === "stages") td = el("td", {}, dots(r.stages));
      else if (key === "xerr" || key === "sheet") td = el("td", { class: "num", text: pct(r[key]) });
      else td = el("td", { class: typeof r[key] === "number" ? "num" : null, text: fmt(r[key]) });
      tr.append(td);
    }
    const box = el("input", { type: "checkbox", class: "qa-exclude", title: "exclude from export" });
    box.checked = !!mark.exclude;
    box.addEventListener("change", () => {
      setMark(r.id, box.checked, null);
      tr.classList.toggle("excluded", box.checked);
    });
    const note = el("input", { type: "text", class: "note", placeholder: "note", value: mark.note || "" });
    note.addEventListener("change", () => setMark(r.id, null, note.value));
    tr.append(el("td", {}, box, " ", note));
    body.append(tr);
  }
  $("#grid tbody").replaceChildren(body);
  document.querySelectorAll("#grid th").forEach((th) => {
    th.classList.toggle("sorted", th.dataset.key === V.sort.key);
    th.classList.toggle("desc", th.dataset.key === V.sort.key && V.sort.desc);
  });
  $("#count").textContent = n + (n === 1 ? " asset" : " assets");
  $("#count").dataset.count = n;
  $("#page-info").textContent = "page " + (V.page + 1) + " of " + pages;
  $("#prev").disabled = V.page === 0;
  $("#next").disabled = V.page >= pages - 1;
}

function drawSummary() {
  const s = V.summary;
  $("#domain").textContent = s.domain + " — " + s.n_assets + " assets";
  if (s.status && s.status.length) {
    const t = el(
      "table",
      { class: "status" },
      el(
        "tr",
        {},
        ...["stage", "ok", "rejected", "failed", "pending", "stale", "top reasons"].map((h) => el("th", { text: h })),
      ),
    );
    for (const r of s.status)
      t.append(
        el(
          "tr",
          {},
          el("td", { text: r.stage }),
          el("td", { text: r.ok }),
          el("td", { text: r.rejected }),
          el("td", { text: r.failed }),
          el("td", { text: r.pending === null ? "?" : r.pending }),
          el("td", { text: r.stale }),
          el("td", { text: r.reasons.map(([k, v]) => k + " " + v).join(", ") }),
        ),
      );
    $("#status-table").replaceChildren(t);
  }
  $("#plots").replaceChildren(
    ...(s.plots || []).map((p) => el("a", { href: p, target: "_blank" }, el("img", { src: p, alt: p }))),
  );
  const gal = s.gallery || [];
  $("#gallery-box").hidden = !gal.length;
  $("#gallery").replaceChildren(
    ...gal.map(([a, src]) =>
      el(
        "figure",
        { onclick: () => (location.hash = "#/asset/" + a) },
        el("img", { src: src, loading: "lazy", alt: a }),
        el("figcaption", { class: "gcap", "data-id": a, text: a }),
      ),
    ),
  );
  const opt = (sel, values) => {
    for (const [v, label] of values) $(sel).append(el("option", { value: v, text: label }));
  };
  opt(
    "#f-status",
    s.statuses.map((x) => [x, x]),
  );
  opt(
    "#f-reason",
    s.reasons.map(([k, n]) => [k, k + " (" + n + ")"]),
  );
  opt(
    "#f-family",
    s.families.map((x) => [x, x]),
  );
}
function fillGalleryCaptions() {
  const by = new Map(V.rows.map((r) => [r.id, r]));
  document.querySelectorAll("#gallery .gcap").forEach((c) => {
    const r = by.get(c.dataset.id);
    if (r) c.textContent = r.label + " — " + r.stage + ": " + (r.reason || r.status);
  });
}

// ------------------------------------------------------------------ asset page
function stageTable(name, row) {
  const none = el("span", { class: "badge s-pending", text: "not run" });
  const t = el("table", {}, el("caption", {}, name + " ", row ? badge(row.status) : none));
  if (!row) {
    t.append(el("tr", {}, el("td", { text: "no row for this asset" })));
    return t;
  }
  for (const [k, v] of Object.entries(row)) t.append(el("tr", {}, el("td", { text: k }), el("td", { text: fmt(v) })));
  return t;
}
function viewCard(v) {
  const K = v.K || [];
  const cam = el(
    "table",
    {},
    el("tr", {}, el("td", { text: "fx, fy" }), el("td", { text: K.length ? fmt(K[0]) + ", " + fmt(K[4]) : "" })),
    el("tr", {}, el("td", { text: "cx, cy" }), el("td", { text: K.length ? fmt(K[2]) + ", " + fmt(K[5]) : "" })),
    el("tr", {}, el("td", { text: "position" }), el("td", { text: fmt(v.position) })),
    el(
      "tr",
      {},
      el("td", { text: "az, el, fov" }),
      el("td", { text: [v.azimuth_deg, v.elevation_deg, v.fov_deg].map(fmt).join("°, ") + "°" }),
    ),
    el("tr", {}, el("td", { text: "distance" }), el("td", { text: fmt(v.distance) })),
    el("tr", {}, el("td", { text: "coverage" }), el("td", { text: pct(v.coverage) })),
    el(
      "tr",
      {},
      el("td", { text: "saturated" }),
      el("td", {
        class: v.saturated ? "flag" : null,
        text: pct(v.saturated_share) + (v.saturated ? " (flagged)" : ""),
      }),
    ),
    el("tr", {}, el("td", { text: "black" }), el("td", { text: pct(v.black_share) })),
  );
  const flags = ["empty", "clipped", "black"].filter((f) => v[f]);
  return el(
    "figure",
    { class: "view", "data-view": v.view },
    el(
      "div",
      { class: "frame" },
      v.image
        ? el("img", { class: "image", src: v.image, alt: "view " + v.view, loading: "lazy" })
        : el("p", { class: "muted", text: "in the asset's pack, not in the card" }),
      v.mask ? el("img", { class: "overlay", src: v.mask, alt: "", loading: "lazy" }) : null,
    ),
    el(
      "figcaption",
      {},
      el("b", { text: "view " + v.view }),
      flags.length ? el("span", { class: "flag", text: " " + flags.join(", ") }) : null,
    ),
    el(
      "details",
      { open: true },
      el("summary", { text: "camera" }),
      cam,
      el("div", { class: "muted c2w", text: "c2w (OpenCV) " + fmt(v.c2w) }),
    ),
  );
}
async function showAsset(id) {
  $("#grid-view").hidden = true;
  const box = $("#asset-view");
  box.hidden = false;
  box.replaceChildren(el("p", { text: "Loading " + id + "…" }));
  let a = V.assets.get(id);
  if (!a) {
    try {
      a = await loadData("data/asset/" + id + ".js", "asset", id);
    } catch (e) {
      box.replaceChildren(el("p", { text: String(e) }));
      return;
    }
    V.assets.set(id, a);
  }
  const mark = V.marks[id] || {};
  const ex = el("input", { type: "checkbox", id: "a-exclude" });
  ex.checked = !!mark.exclude;
  ex.addEventListener("change", () => setMark(id, ex.checked, null));
  const note = el("input", { type: "text", id: "a-note", placeholder: "note", value: mark.note || "", size: 40 });
  note.addEventListener("change", () => setMark(id, null, note.value));
  const head = el(
    "div",
    { class: "head" },
    el(
      "div",
      {},
      el("h2", { text: a.label + " " }, badge(a.status)),
      el("div", { class: "muted", text: a.id + (a.stage ? " — stopped at " + a.stage : "") }),
      el("p", {}, el("a", { href: "#/", text: "‹ back to the grid" })),
    ),
    el("div", { class: "qa" }, el("label", {}, ex, " exclude from export"), " ", note),
  );
  const parts = [head];
  if (a.status === "rejected" || a.status === "failed") {
    parts.push(
      el(
        "div",
        { class: "why", id: "why" },
        el("b", { text: a.stage + ": " + (a.reason || a.status) }),
        el("pre", { text: a.error || "(no error text)" }),
        a.gallery
          ? el(
              "div",
              {},
              el("h3", { text: "source mesh" }),
              el("img", { class: "picture", id: "source-thumb", src: a.gallery, alt: "source mesh" }),
            )
          : el("p", { class: "muted", text: "no source mesh to draw" }),
      ),
    );
  }
  if (a.views.length) {
    const tog = el("input", { type: "checkbox", id: "overlay-toggle" });
    tog.checked = true;
    const views = el("div", { class: "views" }, ...a.views.map(viewCard));
    tog.addEventListener("change", () => views.parentElement.classList.toggle("no-overlay", !tog.checked));
    parts.push(
      el("h2", { text: a.views.length + " views " }),
      el("label", {}, tog, " mask overlay"),
      el("div", {}, views),
    );
  }
  if (a.points)
    parts.push(
      el("h2", { text: "point cloud (coloured by confidence)" }),
      el("img", { class: "picture", id: "points", src: a.points, alt: "point cloud" }),
    );
  const rows = el("div", { class: "rows" }, ...V.summary.stages.map((s) => stageTable(s, a.rows[s])));
  parts.push(el("h2", { text: "stage rows" }), rows);
  box.replaceChildren(...parts);
  window.scrollTo(0, 0);
}
function route() {
  const m = location.hash.match(/^#\/asset\/([0-9a-zA-Z_.-]+)/);
  if (m) showAsset(m[1]);
  else {
    $("#asset-view").hidden = true;
    $("#grid-view").hidden = false;
    drawGrid();
  }
}

// ------------------------------------------------------------------ start
async function main() {
  V.summary = await loadData("data/summary.js", "summary", null);
  loadMarks();
  storeMarks();
  drawSummary();
  drawHead();
  for (const id of ["#f-status", "#f-reason", "#f-family", "#f-saturated", "#f-qa"])
    $(id).addEventListener("change", applyFilters);
  $("#f-text").addEventListener("input", applyFilters);
  $("#prev").addEventListener("click", () => {
    V.page--;
    drawGrid();
  });
  $("#next").addEventListener("click", () => {
    V.page++;
    drawGrid();
  });
  $("#qa-download").addEventListener("click", downloadQa);
  $("#qa-save").addEventListener("click", saveQaToFolder);
  $("#qa-clear").addEventListener("click", () => {
    V.marks = {};
    storeMarks(true);
    drawGrid();
  });
  window.addEventListener("hashchange", route);
  // the first chunk draws the first page; the rest load behind it, then filters see every row
  const first = await loadData("data/rows-0000.js", "rows", 0);
  V.rows = toRows(first);
  V.chunksLoaded = 1;
  V.filtered = V.rows.slice();
  $("#loading").hidden = true;
  route();
  window.VOLSURF_FIRST_GRID_MS = performance.now();
  document.body.dataset.grid = "first";
  for (let i = 1; i < V.summary.chunks; i++) {
    $("#chunks").textContent = "loading rows " + i + " / " + V.summary.chunks;
    V.rows.push(...toRows(await loadData("data/rows-" + String(i).padStart(4, "0") + ".js", "rows", i)));
    V.chunksLoaded = i + 1;
  }
  $("#chunks").textContent = "";
  fillGalleryCaptions();
  applyFilters();
  document.body.dataset.grid = "all";
}
main().catch((e) => {
  $("#loading").textContent = "Cannot open the card: " + e.message;
});
