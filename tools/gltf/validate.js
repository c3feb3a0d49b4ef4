#!/usr/bin/env node
// Validate a .gltf/.glb with the Khronos glTF validator, loading its external files (textures,
// buffers) from beside it. Prints the validator's JSON report on stdout.
// Exit status: 0 no errors, 1 the asset has errors, 2 the validator could not run.
// Usage: node tools/gltf/validate.js FILE.gltf
"use strict";
const fs = require("fs");
const path = require("path");
const validator = require("gltf-validator");

const file = process.argv[2];
if (!file) {
  console.error("usage: validate.js FILE.gltf");
  process.exit(2);
}
const full = path.resolve(file);
validator
  .validateBytes(new Uint8Array(fs.readFileSync(full)), {
    uri: path.basename(full),
    maxIssues: 0,
    writeTimestamp: false,
    externalResourceFunction: (uri) =>
      new Promise((resolve, reject) => {
        fs.readFile(path.resolve(path.dirname(full), decodeURIComponent(uri)), (err, data) =>
          err ? reject(err.toString()) : resolve(new Uint8Array(data)));
      }),
  })
  .then((report) => {
    console.log(JSON.stringify(report, null, 2));
    process.exit(report.issues.numErrors > 0 ? 1 : 0);
  })
  .catch((error) => {
    console.error(String(error));
    process.exit(2);
  });
