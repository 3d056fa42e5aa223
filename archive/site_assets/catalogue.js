// The catalogue page: every session and capture of the catalog, filtered in place.
"use strict";
(function () {
  const { el, text, link } = window.MocapPage;
  const data = window.MOCAP_CATALOGUE;
  const hasVerdict = data.columns.includes("qc_verdict");
  const selects = ["performer", "piece", "marker_set", "status", "fixity_status"].concat(hasVerdict ? ["qc_verdict"] : []);
  const captureColumns = [
    ["capture", (r) => link(r.href, r.capture_id || r.original_file || r.sha256)],
    ["status", (r) => el("span", { class: "status-" + r.status }, r.status)],
    ["session", (r) => text(r.session_id)],
    ["performer", (r) => text(r.performer)],
    ["piece", (r) => text(r.piece)],
    ["date", (r) => text(r.capture_date)],
    ["marker set", (r) => text(r.marker_set)],
    ["validation", (r) => text(r.validation_status)],
    ["fixity", (r) => text(r.fixity_status)],
  ];
  if (hasVerdict) captureColumns.push(["QC verdict", (r) => el("span", { class: "verdict-" + r.qc_verdict }, text(r.qc_verdict))]);
  captureColumns.push(["versions", (r) => text(r.n_derived)]);
  captureColumns.push(["reason", (r) => text(r.quarantine_reason)]);

  const count = (n, one, many) => `${n} ${n === 1 ? one : many}`;
  document.getElementById("summary").textContent = `${count(data.captures.length, "original", "originals")} ` +
    `(${count(data.sessions.length, "session", "sessions")} archived), from ${data.archive}`;
  if (hasVerdict) document.getElementById("f-qc-label").hidden = false;

  for (const key of selects) {
    const select = document.getElementById("f-" + key);
    const values = [...new Set(data.captures.map((r) => r[key]).filter((v) => v !== null && v !== undefined))].sort();
    select.append(el("option", { value: "" }, "(all)"));
    for (const v of values) select.append(el("option", { value: v }, v));
    select.addEventListener("change", render);
  }
  document.getElementById("f-search").addEventListener("input", render);
  document.getElementById("f-date").addEventListener("input", render);
  document.getElementById("f-clear").addEventListener("click", () => {
    for (const key of selects) document.getElementById("f-" + key).value = "";
    document.getElementById("f-search").value = "";
    document.getElementById("f-date").value = "";
    render();
  });

  function matches(row) {
    for (const key of selects) {
      const want = document.getElementById("f-" + key).value;
      if (want && row[key] !== want) return false;
    }
    const date = document.getElementById("f-date").value.trim();
    if (date && !String(row.capture_date || "").startsWith(date)) return false;
    const words = document.getElementById("f-search").value.trim().toLowerCase().split(/\s+/).filter(Boolean);
    const hay = Object.values(row).map(text).join(" ").toLowerCase();
    return words.every((w) => hay.includes(w));
  }

  function fill(tableId, headers, rows, rowAttrs) {
    const t = document.getElementById(tableId);
    t.tHead.replaceChildren(el("tr", {}, ...headers.map((h) => el("th", {}, h))));
    t.tBodies[0].replaceChildren(...rows.map((r) => {
      const tr = el("tr", rowAttrs(r));
      for (const cell of r.cells) tr.append(el("td", cell.cls ? { class: cell.cls } : {}, cell.value));
      return tr;
    }));
  }

  function render() {
    const shown = data.captures.filter(matches);
    const sessionIds = new Set(shown.map((r) => r.session_id));
    const sessions = data.sessions.filter((s) => sessionIds.has(s.session_id));
    fill("captures", captureColumns.map((c) => c[0]), shown.map((r) => ({
      row: r,
      cells: captureColumns.map(([name, f]) => ({ value: f(r), cls: name === "reason" ? "reason" : null })),
    })), (r) => ({ "data-capture-id": r.row.capture_id || "", "data-sha256": r.row.sha256 || "", "data-status": r.row.status }));
    fill("sessions", ["session", "performer", "piece", "date", "marker set", "licence", "captures"], sessions.map((s) => ({
      row: s,
      cells: [s.session_id, s.performer, s.piece, s.capture_date, s.marker_set, s.licence, s.n_captures]
        .map((v) => ({ value: text(v) })),
    })), (r) => ({ "data-session-id": r.row.session_id }));
    document.getElementById("n-captures").textContent = `(${shown.length} of ${data.captures.length})`;
    document.getElementById("n-sessions").textContent = `(${sessions.length} of ${data.sessions.length})`;
  }
  render();
})();
