// The Khronos glTF validator on one file: prints its report's issue counts and messages as JSON.
import { readFileSync } from "node:fs";
import validator from "gltf-validator";

const path = process.argv[2];
const report = await validator.validateBytes(new Uint8Array(readFileSync(path)), {
  uri: path,
  externalResourceFunction: () => Promise.reject(new Error("no external resources")),
});
console.log(JSON.stringify({ issues: report.issues, info: report.info }));
