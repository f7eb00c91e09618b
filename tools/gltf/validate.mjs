// Validate glTF files with the Khronos glTF-Validator; print one JSON report per file
// (a JSON array on stdout). Usage: node validate.mjs FILE.glb [FILE.gltf ...]
import { readFile } from "node:fs/promises";
import path from "node:path";
import validator from "gltf-validator";

const out = [];
for (const file of process.argv.slice(2)) {
  const data = new Uint8Array(await readFile(file));
  const dir = path.dirname(file);
  const report = await validator.validateBytes(data, {
    uri: path.basename(file),
    maxIssues: 200,
    externalResourceFunction: async (uri) => new Uint8Array(await readFile(path.join(dir, decodeURIComponent(uri)))),
  });
  out.push({ file, issues: report.issues, info: report.info, validatorVersion: report.validatorVersion });
}
process.stdout.write(JSON.stringify(out));
