// Copies Swagger UI (npm's swagger-ui-dist) into dist/docs-assets, so that the API's /docs works on a
// lab PC without internet (FastAPI's default loads it from a CDN). Run by `npm run build`, after Vite.
import { copyFileSync, mkdirSync } from "node:fs";
import { createRequire } from "node:module";
import { dirname, join } from "node:path";

const require = createRequire(import.meta.url);
const source = dirname(require.resolve("swagger-ui-dist/package.json"));
const target = join(dirname(new URL(import.meta.url).pathname), "..", "dist", "docs-assets");
mkdirSync(target, { recursive: true });
for (const name of ["swagger-ui-bundle.js", "swagger-ui.css", "favicon-32x32.png"]) {
  copyFileSync(join(source, name), join(target, name));
}
