// The dashboard's build: `npm run build` writes web/dist, which `paintlab serve` serves at /.
// `npm run dev` serves the sources with hot reload and sends /api to a server on :8000.
import { defineConfig } from "vite";

export default defineConfig({
  build: { outDir: "dist", emptyOutDir: true, sourcemap: true, target: "es2022" },
  server: { proxy: { "/api": process.env.PAINTLAB_API ?? "http://127.0.0.1:8000" } },
});
