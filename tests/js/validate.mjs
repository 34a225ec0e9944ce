// Validate glTF / GLB files with the Khronos glTF-Validator: `node validate.mjs FILE...`
// prints one JSON report per file, one a line (the validator's own report format).
import { readFile } from "node:fs/promises";
import validator from "gltf-validator";

for (const path of process.argv.slice(2)) {
  const data = new Uint8Array(await readFile(path));
  const report = await validator.validateBytes(data, {
    uri: path,
    maxIssues: 1000,
    externalResourceFunction: (uri) => Promise.reject(new Error(`external resource ${uri}`)),
  });
  console.log(JSON.stringify(report));
}
