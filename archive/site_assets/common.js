// Helpers shared by the archive browser's pages.
"use strict";
window.MocapPage = (function () {
  function el(tag, attrs, ...children) {
    const node = document.createElement(tag);
    for (const [k, v] of Object.entries(attrs || {})) {
      if (v === null || v === undefined) continue;
      if (k === "class") node.className = v; else node.setAttribute(k, v);
    }
    for (const c of children) {
      if (c === null || c === undefined) continue;
      node.append(c instanceof Node ? c : String(c));
    }
    return node;
  }
  function text(value) {
    if (value === null || value === undefined) return "";
    if (typeof value === "object") return JSON.stringify(value);
    return String(value);
  }
  function table(headers, rows) {
    const t = el("table", {});
    if (headers) t.append(el("thead", {}, el("tr", {}, ...headers.map((h) => el("th", {}, h)))));
    const body = el("tbody", {});
    for (const r of rows) body.append(el("tr", {}, ...r.map((c) => (c instanceof Node && c.tagName === "TD") ? c : el("td", {}, c))));
    t.append(body);
    return t;
  }
  // Nested parameters as one "a.b = value" line each.
  function flat(value, prefix) {
    if (value && typeof value === "object" && !Array.isArray(value) && Object.keys(value).length) {
      return Object.keys(value).sort().flatMap((k) => flat(value[k], (prefix ? prefix + "." : "") + k));
    }
    return prefix ? [`${prefix} = ${JSON.stringify(value)}`] : [];
  }
  function link(href, label) { return href ? el("a", { href }, label) : label; }
  function bytes(n) {
    if (n < 1024) return n + " B";
    if (n < 1024 * 1024) return (n / 1024).toFixed(1) + " kB";
    return (n / 1024 / 1024).toFixed(1) + " MB";
  }
  function decode(b64) {
    const raw = atob(b64);
    const out = new Uint8Array(raw.length);
    for (let i = 0; i < raw.length; i++) out[i] = raw.charCodeAt(i);
    return out;
  }
  return { el, text, table, flat, link, bytes, decode };
})();
