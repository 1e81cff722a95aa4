// node validate.mjs FILE.glb|FILE.gltf -> the Khronos validator's report (JSON) on stdout.
import { readFileSync } from "node:fs";
import validator from "gltf-validator";

const path = process.argv[2];
const report = await validator.validateBytes(new Uint8Array(readFileSync(path)), { uri: path, maxIssues: 100 });
console.log(JSON.stringify(report));
