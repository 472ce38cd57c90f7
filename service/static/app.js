// gimbal-mc web pages: the jobs list with the submit form, and one job's page.
// Plain script, no build step and nothing fetched from elsewhere: everything below
// calls this server's JSON API. Text from the server is put in the page with
// textContent only (a job's name is user input).
"use strict";

const BASE = document.body.dataset.base || "";
const TOKEN_KEY = "gimbal-mc.token";
const FINAL = new Set(["successful", "failed", "dismissed"]);
const POLL_MS = 1000;
const PAGE_SIZE = 50;

// ------------------------------------------------------------------ API calls

function token() {
  return sessionStorage.getItem(TOKEN_KEY) || "";
}

function authHeaders(extra) {
  const h = Object.assign({}, extra || {});
  const t = token();
  if (t) h.Authorization = "Bearer " + t;
  return h;
}

// fetch BASE + path; resolves to {ok, status, body, resp}; body is parsed JSON when the
// response says so, else text. Network failures resolve with status 0.
async function api(path, options) {
  const opts = Object.assign({}, options || {});
  opts.headers = authHeaders(Object.assign({Accept: "application/json"}, opts.headers || {}));
  let resp;
  try {
    resp = await fetch(BASE + path, opts);
  } catch (e) {
    return {ok: false, status: 0, body: {title: "the server cannot be reached", detail: String(e)}, resp: null};
  }
  const type = resp.headers.get("content-type") || "";
  let body;
  if (type.includes("json")) {
    try { body = await resp.json(); } catch (e) { body = null; }
  } else {
    body = await resp.text();
  }
  return {ok: resp.ok, status: resp.status, body: body, resp: resp};
}

// A problem-details body (RFC 9457) or FastAPI's {"detail": [...]} as
// {title, items: [{field, message}]}.
function problem(status, body) {
  const out = {title: "", items: []};
  if (body && typeof body === "object") {
    out.title = [body.title, typeof body.detail === "string" ? body.detail : ""].filter(Boolean).join(": ");
    const lists = [body.errors, body.invalid_params, body["invalid-params"], Array.isArray(body.detail) ? body.detail : null];
    for (const list of lists) {
      if (!Array.isArray(list)) continue;
      for (const e of list) {
        if (!e || typeof e !== "object") { out.items.push({field: "", message: String(e)}); continue; }
        let field = e.field ?? e.name ?? e.pointer ?? e.loc ?? "";
        if (Array.isArray(field)) field = field.filter((x) => x !== "body").join(".");
        const message = e.message ?? e.msg ?? e.reason ?? e.detail ?? JSON.stringify(e);
        out.items.push({field: String(field), message: String(message)});
      }
    }
  } else if (typeof body === "string" && body) {
    out.title = body.slice(0, 300);
  }
  if (!out.title) out.title = "HTTP " + status;
  if (status === 401 || status === 403) out.title += " (enter the server's bearer token above)";
  return out;
}

function showProblem(box, status, body) {
  const p = problem(status, body);
  box.replaceChildren();
  const head = document.createElement("p");
  head.className = "problem-title";
  head.textContent = p.title;
  box.append(head);
  if (p.items.length) {
    const ul = document.createElement("ul");
    for (const it of p.items) {
      const li = document.createElement("li");
      if (it.field) {
        const code = document.createElement("code");
        code.className = "field";
        code.textContent = it.field;
        li.append(code, ": ");
      }
      li.append(it.message);
      ul.append(li);
    }
    box.append(ul);
  }
  box.hidden = false;
}

function hideProblem(box) {
  box.hidden = true;
  box.replaceChildren();
}

// ------------------------------------------------------------------ small helpers

function el(tag, attrs, ...children) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (v === undefined || v === null) continue;
    if (k === "class") e.className = v;
    else if (k === "dataset") Object.assign(e.dataset, v);
    else e.setAttribute(k, v);
  }
  for (const c of children) if (c !== undefined && c !== null) e.append(c);
  return e;
}

function jobId(job) {
  return job.jobID ?? job.id ?? job.job_id;
}

function when(iso) {
  if (!iso) return "";
  const d = new Date(iso);
  return isNaN(d) ? String(iso) : d.toLocaleString();
}

function fmt(v) {
  if (v === null || v === undefined) return "";
  if (typeof v === "number") {
    if (Number.isInteger(v)) return String(v);
    return Math.abs(v) >= 1e-3 && Math.abs(v) < 1e6 ? String(Number(v.toPrecision(4))) : v.toExponential(3);
  }
  if (typeof v === "object") return JSON.stringify(v);
  return String(v);
}

// The status, and the phase while there is one: "running · finalizing" for the seconds
// of statistics and report after the last sample, when progress already reads 100 %.
function statusBadge(status, phase) {
  return el("span", {class: "status status-" + status, dataset: phase ? {phase: phase} : {}},
    phase ? status + " · " + phase : status);
}

// The first characters of an id: enough to tell jobs apart in a list (the cell's title
// and the link carry the whole id).
const SHORT_ID = 8;
function shortId(id) {
  const s = String(id);
  return s.length > SHORT_ID ? s.slice(0, SHORT_ID) + "…" : s;
}

function progressCell(job) {
  const pct = Number(job.progress ?? 0);
  return el("span", {class: "progress"},
    el("progress", {max: "100", value: String(pct)}), " " + pct + "%");
}

function samplesText(job) {
  const done = job.samples_done, total = job.samples_total;
  return done === undefined ? "" : done + " / " + (total ?? "?");
}

// Repeats fn every POLL_MS until it returns false; a hidden tab polls no more than
// every 5 s. Never overlaps two calls.
function poll(fn) {
  let stopped = false;
  async function tick() {
    if (stopped) return;
    let again = true;
    try { again = (await fn()) !== false; } catch (e) { console.error(e); }
    if (again && !stopped) setTimeout(tick, document.hidden ? 5 * POLL_MS : POLL_MS);
  }
  tick();
  return () => { stopped = true; };
}

async function cancelJob(id, stateBox) {
  const r = await api("/jobs/" + encodeURIComponent(id), {method: "DELETE"});
  if (!r.ok && stateBox) showProblem(stateBox, r.status, r.body);
  return r;
}

// ------------------------------------------------------------------ token form

function setupToken(onChange) {
  const form = document.getElementById("token-form");
  const input = document.getElementById("token");
  const state = document.getElementById("token-state");
  const show = () => { state.textContent = token() ? "token set for this tab" : "no token"; };
  form.addEventListener("submit", (ev) => {
    ev.preventDefault();
    const t = input.value.trim();
    if (t) sessionStorage.setItem(TOKEN_KEY, t); else sessionStorage.removeItem(TOKEN_KEY);
    input.value = "";
    show();
    if (onChange) onChange();
  });
  document.getElementById("token-clear").addEventListener("click", () => {
    sessionStorage.removeItem(TOKEN_KEY);
    input.value = "";
    show();
    if (onChange) onChange();
  });
  show();
}

// ------------------------------------------------------------------ jobs page

function newIdempotencyKey() {
  if (window.crypto && crypto.randomUUID) return crypto.randomUUID();
  const a = new Uint8Array(16);
  crypto.getRandomValues(a);
  return Array.from(a, (b) => b.toString(16).padStart(2, "0")).join("");
}

function jobsPage() {
  const examples = JSON.parse(document.getElementById("examples").textContent || "[]");
  const select = document.getElementById("example");
  const textarea = document.getElementById("spec");
  const form = document.getElementById("submit-form");
  const errors = document.getElementById("form-errors");
  const submitState = document.getElementById("submit-state");
  const button = document.getElementById("submit-button");
  const tbody = document.querySelector("#jobs-table tbody");
  const noJobs = document.getElementById("no-jobs");
  const listState = document.getElementById("list-state");
  const filter = document.getElementById("status-filter");
  let offset = 0;
  // one key per spec text: a double click (or a retry after a lost response) submits
  // the same job once; editing the spec makes a new job
  let idemKey = newIdempotencyKey();

  for (const ex of examples) select.append(el("option", {value: ex.file}, ex.name + " (" + ex.file + ")"));
  select.addEventListener("change", () => {
    const ex = examples.find((e) => e.file === select.value);
    if (!ex) return;
    textarea.value = JSON.stringify(ex.spec, null, 2);
    idemKey = newIdempotencyKey();
    hideProblem(errors);
  });
  textarea.addEventListener("input", () => { idemKey = newIdempotencyKey(); });

  form.addEventListener("submit", async (ev) => {
    ev.preventDefault();
    hideProblem(errors);
    submitState.textContent = "";
    let spec;
    try {
      spec = JSON.parse(textarea.value);
    } catch (e) {
      showProblem(errors, 0, {title: "the spec is not valid JSON", errors: [{field: "spec", message: e.message}]});
      return;
    }
    button.disabled = true;
    submitState.textContent = "submitting...";
    const r = await api("/processes/dispersion-campaign/execution", {
      method: "POST",
      headers: {"Content-Type": "application/json", "Idempotency-Key": idemKey},
      body: JSON.stringify(spec),
    });
    button.disabled = false;
    if (!r.ok) {
      submitState.textContent = "";
      showProblem(errors, r.status, r.body);
      return;
    }
    const id = r.body && typeof r.body === "object" ? jobId(r.body) : null;
    submitState.replaceChildren("submitted: ",
      id ? el("a", {href: BASE + "/ui/jobs/" + encodeURIComponent(id), id: "submitted-link"}, id) : "");
    idemKey = newIdempotencyKey();
    offset = 0;
    refresh();
  });

  filter.addEventListener("change", () => { offset = 0; refresh(); });
  document.getElementById("prev-page").addEventListener("click", () => { offset = Math.max(0, offset - PAGE_SIZE); refresh(); });
  document.getElementById("next-page").addEventListener("click", () => { offset += PAGE_SIZE; refresh(); });

  function row(job) {
    const id = jobId(job);
    const cancel = FINAL.has(job.status) ? "" :
      el("button", {type: "button", class: "cancel", dataset: {jobId: id}}, "Cancel");
    const href = BASE + "/ui/jobs/" + encodeURIComponent(id);
    return el("tr", {dataset: {jobId: id, status: job.status}},
      el("td", {class: "job-id", title: id}, el("a", {href: href}, el("code", {}, shortId(id)))),
      el("td", {}, el("a", {href: href, class: "job-link"}, job.name || id)),
      el("td", {class: "seed"}, fmt(job.seed)),
      el("td", {class: "n"}, fmt(job.samples_total)),
      el("td", {class: "status-cell"}, statusBadge(job.status, job.phase)),
      el("td", {}, progressCell(job)),
      el("td", {class: "samples"}, samplesText(job)),
      el("td", {class: "created", title: job.created || ""}, when(job.created)),
      el("td", {}, cancel));
  }

  tbody.addEventListener("click", async (ev) => {
    const b = ev.target.closest("button.cancel");
    if (!b) return;
    b.disabled = true;
    await cancelJob(b.dataset.jobId, errors);
    refresh();
  });

  let busy = false;
  async function refresh() {
    if (busy) return;
    busy = true;
    try {
      const q = new URLSearchParams({limit: String(PAGE_SIZE), offset: String(offset)});
      if (filter.value) q.set("status", filter.value);
      const r = await api("/jobs?" + q.toString());
      if (!r.ok) {
        const p = problem(r.status, r.body);
        listState.textContent = p.title;
        return;
      }
      const jobs = Array.isArray(r.body) ? r.body : (r.body.jobs || []);
      // rows whose job has not changed are kept as they are (no flicker, a click or a
      // text selection in them survives the poll)
      const kept = new Map();
      for (const tr of tbody.children) kept.set(tr.dataset.jobId, tr);
      tbody.replaceChildren(...jobs.map((job) => {
        const old = kept.get(String(jobId(job)));
        const key = JSON.stringify([job.status, job.phase, job.progress, job.samples_done, job.samples_total,
          job.updated, job.name, job.seed]);
        if (old && old.dataset.key === key) return old;
        const tr = row(job);
        tr.dataset.key = key;
        return tr;
      }));
      noJobs.hidden = jobs.length > 0;
      listState.textContent = "updated " + new Date().toLocaleTimeString();
      document.getElementById("prev-page").disabled = offset === 0;
      document.getElementById("next-page").disabled = jobs.length < PAGE_SIZE;
    } finally {
      busy = false;
    }
  }

  setupToken(refresh);
  poll(refresh);
}

// ------------------------------------------------------------------ job page

// The summary JSON as a list of row objects, whatever the orientation it comes in:
// rows, {rows|records|summary|data: rows}, {columns, data: [[...]]} or {column: [values]}.
function summaryRows(body) {
  if (Array.isArray(body)) return body;
  if (!body || typeof body !== "object") return [];
  for (const k of ["rows", "records", "summary", "data", "items"]) {
    const v = body[k];
    if (!Array.isArray(v)) continue;
    if (v.length && Array.isArray(v[0]) && Array.isArray(body.columns)) {
      return v.map((r) => Object.fromEntries(body.columns.map((c, i) => [typeof c === "object" ? c.name : c, r[i]])));
    }
    return v;
  }
  const cols = Object.keys(body);
  if (cols.length && cols.every((c) => Array.isArray(body[c]))) {
    const n = body[cols[0]].length;
    return Array.from({length: n}, (_, i) => Object.fromEntries(cols.map((c) => [c, body[c][i]])));
  }
  return [];
}

// One table per value of the "kind" column (marginal, paired, quantile_diff, worse_by,
// compliance), each with only the columns that have a value in that table.
function summaryTables(rows) {
  const groups = new Map();
  for (const r of rows) {
    const g = r.kind ?? r.table ?? "summary";
    if (!groups.has(g)) groups.set(g, []);
    groups.get(g).push(r);
  }
  const out = [];
  for (const [name, group] of groups) {
    const cols = [];
    for (const r of group) {
      for (const [k, v] of Object.entries(r)) {
        if (k !== "kind" && k !== "table" && v !== null && v !== undefined && !cols.includes(k)) cols.push(k);
      }
    }
    const table = el("table", {class: "summary", dataset: {table: name}},
      el("caption", {}, name),
      el("thead", {}, el("tr", {}, ...cols.map((c) => el("th", {}, c)))),
      el("tbody", {}, ...group.map((r) => el("tr", {}, ...cols.map((c) => el("td", {class: typeof r[c] === "number" ? "num" : ""}, fmt(r[c])))))));
    out.push(table);
  }
  return out;
}

// Saves a response body as a file. Used when a token is set: a plain link cannot send it.
async function download(path, filename, errorBox) {
  let resp;
  try {
    resp = await fetch(BASE + path, {headers: authHeaders()});
  } catch (e) {
    showProblem(errorBox, 0, {title: "download failed", detail: String(e)});
    return;
  }
  if (!resp.ok) {
    let body = null;
    try { body = await resp.json(); } catch (e) { /* not JSON */ }
    showProblem(errorBox, resp.status, body);
    return;
  }
  const url = URL.createObjectURL(await resp.blob());
  const a = el("a", {href: url, download: filename});
  document.body.append(a);
  a.click();
  a.remove();
  setTimeout(() => URL.revokeObjectURL(url), 60000);
}

// The verdict, from the report's #verdict section: its sentences, copied as text (the
// report itself stays in its sandboxed frame), shown at the top of the results.
function showVerdict(reportHtml) {
  const doc = new DOMParser().parseFromString(reportHtml, "text/html");
  const items = doc.querySelectorAll("#verdict li");
  const box = document.getElementById("verdict");
  if (!box || !items.length) return;
  const list = document.getElementById("verdict-list");
  list.replaceChildren(...Array.from(items, (li) => {
    const head = li.querySelector(".conclusion");
    const rest = li.textContent.slice(head ? head.textContent.length : 0).trim();
    return el("li", {}, ...(head ? [el("strong", {}, head.textContent), " "] : []), rest);
  }));
  box.hidden = false;
}

function jobPage() {
  const id = document.body.dataset.jobId;
  const path = "/jobs/" + encodeURIComponent(id);
  const statusEl = document.getElementById("job-status");
  const progressEl = document.getElementById("job-progress");
  const samplesEl = document.getElementById("job-samples");
  const nameEl = document.getElementById("job-name");
  const details = document.querySelector("#job-details tbody");
  const errorBox = document.getElementById("job-error");
  const cancel = document.getElementById("cancel-button");
  let resultsShown = false;

  cancel.addEventListener("click", async () => {
    cancel.disabled = true;
    await cancelJob(id, errorBox);
    cancel.disabled = false;
    restart();
  });

  document.addEventListener("click", (ev) => {
    const a = ev.target.closest("a.api-download");
    if (!a || !token()) return;  // the plain link works without a token
    ev.preventDefault();
    download(a.getAttribute("href").slice(BASE.length), a.getAttribute("download"), errorBox);
  });

  function showJob(job) {
    nameEl.textContent = job.name || id;
    document.title = "gimbal-mc: " + (job.name || id);
    statusEl.replaceChildren(statusBadge(job.status, job.phase));
    statusEl.dataset.status = job.status;
    statusEl.dataset.phase = job.phase || "";
    progressEl.value = Number(job.progress ?? 0);
    samplesEl.textContent = samplesText(job) + " samples (" + Number(job.progress ?? 0) + "%)";
    cancel.hidden = FINAL.has(job.status);
    const fields = [["id", id], ["status", job.status], ["phase", job.phase], ["message", job.message],
      ["seed", job.seed === null || job.seed === undefined ? "" : fmt(job.seed)], ["samples", samplesText(job)],
      ["created", when(job.created)], ["started", when(job.started)], ["finished", when(job.finished)],
      ["updated", when(job.updated)]];
    details.replaceChildren(...fields.filter(([, v]) => v).map(([k, v]) => el("tr", {}, el("th", {}, k), el("td", {dataset: {field: k}}, String(v)))));
  }

  async function showResults() {
    document.getElementById("downloads").hidden = false;
    const s = await api(path + "/results/summary");
    const box = document.getElementById("summary-tables");
    if (s.ok) {
      box.replaceChildren(...summaryTables(summaryRows(s.body)));
    } else {
      box.replaceChildren();
      showProblem(errorBox, s.status, s.body);
    }
    document.getElementById("summary").hidden = false;
    const rep = await api(path + "/report", {headers: {Accept: "text/html"}});
    if (rep.ok && typeof rep.body === "string") {
      showVerdict(rep.body);
      document.getElementById("report-frame").srcdoc = rep.body;
      // with a token the plain link would be refused: open the copy fetched here instead
      if (token()) document.getElementById("report-link").href = URL.createObjectURL(new Blob([rep.body], {type: "text/html"}));
      document.getElementById("report").hidden = false;
    }
  }

  // A failed or dismissed job has no merged results; the 409 from /results lists the
  // chunk files it finished, which stay downloadable.
  async function showParts() {
    const r = await api(path + "/results");
    const parts = r.body && Array.isArray(r.body.parts) ? r.body.parts : [];
    const list = document.getElementById("parts-list");
    list.replaceChildren(...parts.map((link) => {
      const name = link.title || link.href.split("/").pop();
      return el("li", {}, el("a", {class: "api-download part", href: BASE + link.href, download: id + "-" + name}, name));
    }));
    if (!parts.length) list.replaceChildren(el("li", {class: "muted"}, "none: no chunk had finished"));
    document.getElementById("parts").hidden = false;
  }

  let stop = null;
  async function refresh() {
    const r = await api(path);
    if (!r.ok) {
      showProblem(errorBox, r.status, r.body);
      statusEl.textContent = r.status === 404 ? "not found" : "unknown";
      return r.status !== 404;  // keep trying on a lost token or a restarting server
    }
    hideProblem(errorBox);
    showJob(r.body);
    if (FINAL.has(r.body.status) && !resultsShown) {
      resultsShown = true;
      await (r.body.status === "successful" ? showResults() : showParts());
    }
    return !FINAL.has(r.body.status);
  }

  function restart() {
    if (stop) stop();
    stop = poll(refresh);
  }

  setupToken(restart);
  restart();
}

if (document.body.dataset.page === "jobs") jobsPage();
else if (document.body.dataset.page === "job") jobPage();
