// Landing page: what is loaded, and links into the viewer, the API docs and rerun's web viewer.
// Only same-origin requests (the API of this server).
"use strict";

const params = new URLSearchParams(window.location.search);
const token = params.get("token");
const q = token ? "?token=" + encodeURIComponent(token) : "";

function el(tag, attrs, ...children) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) e.setAttribute(k, v);
  for (const c of children) e.append(c instanceof Node ? c : document.createTextNode(String(c)));
  return e;
}

async function get(path) {
  const r = await fetch(path + q, { credentials: "same-origin" });
  if (!r.ok) throw new Error(path + ": HTTP " + r.status);
  return r.json();
}

function table(header, rows) {
  const t = el("table", {});
  t.append(el("tr", {}, ...header.map((h) => el("th", {}, h))));
  for (const r of rows) t.append(el("tr", {}, ...r.map((c) => el("td", {}, c === null || c === undefined ? "—" : c))));
  return t;
}

async function main() {
  try {
    const [health, links, pols, eps, recs] = await Promise.all([
      get("/api/health"), get("/api/links"), get("/api/policies"), get("/api/episodes"), get("/api/recordings"),
    ]);
    const viewer = document.getElementById("viewer-link");
    viewer.href = links.viewer || "#";
    document.getElementById("docs-link").href = "/docs" + q;
    document.getElementById("recordings-link").href = "/api/recordings" + q;
    document.getElementById("status").textContent =
      `version ${health.version} · ${health.policies} policies · ${health.episodes} episodes · ` +
      `${health.progress.message}` + (health.token_required ? " · token required" : "");
    document.getElementById("messages").textContent = (health.messages || []).join(" · ");

    const pdiv = document.getElementById("policies");
    pdiv.replaceChildren();
    if (!pols.policies.length) {
      pdiv.append(el("p", { class: "empty" }, "No policies loaded. Start with ",
        el("code", {}, "workbench serve --policy DIR"), " or generate sample_data/policies."));
    } else {
      pdiv.append(table(["name", "head", "perception", "grid", "chunk", "loaded"],
        pols.policies.map((p) => [p.name, p.head, p.variant, p.grid ? p.grid.join("x") : null, p.chunk,
          p.error ? "error: " + p.error : (p.loaded ? "yes" : "on first use")])));
    }

    const ediv = document.getElementById("episodes");
    ediv.replaceChildren();
    if (!eps.episodes.length) {
      ediv.append(el("p", { class: "empty" }, "No episodes loaded. Start with ",
        el("code", {}, "workbench serve --episodes DIR"), " or generate sample_data/episodes."));
    } else {
      ediv.append(table(["episode", "task", "frames", "fps", "calibrated", "success"],
        eps.episodes.map((e) => [e.id, e.task, e.frames, e.fps, e.calibrated ? "yes" : "no",
          e.outcome && "success" in e.outcome ? (e.outcome.success ? "yes" : "no") : null])));
    }

    const rdiv = document.getElementById("recordings");
    rdiv.replaceChildren();
    if (!recs.recordings.length) {
      rdiv.append(el("p", { class: "empty" }, "none yet"));
    } else {
      const ul = el("ul", {});
      for (const r of recs.recordings) {
        ul.append(el("li", {}, el("a", { href: `/api/recordings/${r.id}.rrd${q}` }, r.id + ".rrd"), " · ",
          el("a", { href: `/api/recordings/${r.id}/viewer${q}`, target: "_blank", rel: "noopener" }, "open in rerun's web viewer"),
          ` (${(r.bytes / 1e6).toFixed(2)} MB)`));
      }
      rdiv.append(ul);
    }
  } catch (err) {
    const s = document.getElementById("status");
    s.textContent = "cannot reach the API: " + err.message;
    s.className = "bad";
  }
}

main();
