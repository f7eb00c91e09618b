// Dev-time: bundle three.js + GLTFLoader + OrbitControls into one classic script (an IIFE that
// sets window.THREE), minified, for the offline viewer (file:// pages cannot load ES modules).
// Usage: npm install && node build_three.mjs  ->  ../../mi_lego/viewer/three.min.js
import { build } from "esbuild";
import { readFile, writeFile } from "node:fs/promises";

const entry = `
export * from "three";
export { GLTFLoader } from "three/examples/jsm/loaders/GLTFLoader.js";
export { OrbitControls } from "three/examples/jsm/controls/OrbitControls.js";
`;
const pkg = JSON.parse(await readFile(new URL("./node_modules/three/package.json", import.meta.url)));
const licence = (await readFile(new URL("./node_modules/three/LICENSE", import.meta.url), "utf8")).trim();
const res = await build({
  stdin: { contents: entry, resolveDir: new URL(".", import.meta.url).pathname },
  bundle: true, minify: true, format: "iife", globalName: "THREE", write: false, legalComments: "none",
  target: ["chrome100", "firefox100", "safari15"],
});
const banner = `/*! three.js r${pkg.version.split(".")[1]} (${pkg.version}) + GLTFLoader + OrbitControls, bundled by\n` +
  ` * tools/gltf/build_three.mjs for mi-lego's offline viewer.\n *\n * ${licence.split("\n").join("\n * ")}\n */\n`;
const dest = new URL("../../mi_lego/viewer/three.min.js", import.meta.url);
await writeFile(dest, banner + res.outputFiles[0].text);
console.log(`wrote ${dest.pathname} (${(banner.length + res.outputFiles[0].contents.length) / 1024 | 0} KiB)`);
