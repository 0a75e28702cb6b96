// Validate a .glb/.gltf with the Khronos glTF Validator and print its JSON report on stdout.
//
//   node tools/validate_gltf.mjs FILE [--max-issues N]
//
// The npm package `gltf-validator` is looked up in $EMC_NODE_MODULES, else in
// <repo>/.cache/node/node_modules (install it with
// `npm install --prefix .cache/node gltf-validator`; .cache/ is gitignored).
// Exit code: 0 when the report has no errors, 1 when it has errors, 2 on bad usage or when the
// validator is not installed.
import fs from "node:fs";
import path from "node:path";
import { createRequire } from "node:module";
import { fileURLToPath } from "node:url";

const here = path.dirname(fileURLToPath(import.meta.url));
const modules = process.env.EMC_NODE_MODULES || path.join(here, "..", ".cache", "node", "node_modules");
const args = process.argv.slice(2);
if (args.length < 1) {
  console.error("usage: node tools/validate_gltf.mjs FILE [--max-issues N]");
  process.exit(2);
}
const file = path.resolve(args[0]);
const mi = args.indexOf("--max-issues");
const maxIssues = mi >= 0 ? Number(args[mi + 1]) : 100;

let validator;
try {
  validator = createRequire(path.join(modules, "noop.js"))("gltf-validator");
} catch (e) {
  console.error(`gltf-validator not found under ${modules}: run ` +
                "`npm install --prefix .cache/node gltf-validator` (" + e.message + ")");
  process.exit(2);
}
let bytes;
try {
  bytes = new Uint8Array(fs.readFileSync(file));
} catch (e) {
  console.error(`cannot read ${file}: ${e.message}`);
  process.exit(2);
}
const report = await validator.validateBytes(bytes, {
  uri: path.basename(file),
  maxIssues,
  externalResourceFunction: (uri) => new Promise((resolve, reject) => {
    fs.readFile(path.resolve(path.dirname(file), decodeURIComponent(uri)), (err, data) =>
      err ? reject(err.toString()) : resolve(new Uint8Array(data)));
  }),
});
console.log(JSON.stringify(report, null, 1));
process.exit(report.issues.numErrors === 0 ? 0 : 1);
