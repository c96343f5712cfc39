// Validates a .glb with the Khronos glTF validator (npm gltf-validator) and prints its
// report's issue counts and messages as one JSON line. Usage: node validate_gltf.js FILE
const fs = require('fs');
const path = require('path');
const validator = require(path.join(__dirname, '..', '.node_peers', 'node_modules', 'gltf-validator'));
const file = process.argv[2];
const bytes = new Uint8Array(fs.readFileSync(file));
validator
  .validateBytes(bytes, { maxIssues: 100 })
  .then((r) => {
    console.log(JSON.stringify({ issues: r.issues, info: r.info }));
  })
  .catch((e) => {
    console.error('validation failed: ' + e);
    process.exit(2);
  });
