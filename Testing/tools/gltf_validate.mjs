// Validate a glTF 2.0 file with the Khronos glTF Validator; print its report as JSON on stdout.
// Usage: node gltf_validate.mjs FILE.glb  (the gltf-validator package must be resolvable: NODE_PATH)
import { readFile } from "node:fs/promises";
import { createRequire } from "node:module";

const require = createRequire(import.meta.url);
const validator = require("gltf-validator");
const bytes = new Uint8Array(await readFile(process.argv[2]));
const report = await validator.validateBytes(bytes, { maxIssues: 1000 });
process.stdout.write(JSON.stringify(report) + "\n");
