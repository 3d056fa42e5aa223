#!/usr/bin/env node
// Validate one glTF 2.0 file (.glb or .gltf) with the Khronos validator and print the
// report as JSON on stdout. Exit 0 when a report was produced (read numErrors and
// numWarnings from it), 2 when the file could not be validated at all.
"use strict";
const fs = require("fs");
const path = require("path");
const validator = require("gltf-validator");

const file = process.argv[2];
if (!file) {
  console.error("usage: node validate.js FILE.glb|FILE.gltf");
  process.exit(2);
}
const fullPath = path.resolve(file);
const bytes = new Uint8Array(fs.readFileSync(fullPath));

validator
  .validateBytes(bytes, {
    uri: path.basename(fullPath),
    maxIssues: 0,
    externalResourceFunction: (uri) =>
      new Promise((resolve, reject) => {
        const resource = path.resolve(path.dirname(fullPath), decodeURIComponent(uri));
        fs.readFile(resource, (err, data) => (err ? reject(err.toString()) : resolve(new Uint8Array(data))));
      }),
  })
  .then(
    (report) => {
      process.stdout.write(JSON.stringify(report) + "\n");
    },
    (failure) => {
      console.error(String(failure));
      process.exit(2);
    }
  );
