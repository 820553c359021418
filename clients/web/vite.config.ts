import { defineConfig } from 'vite';

// The built demo is served by the FastAPI app at / (service/speechmesh/server/app.py, _mount_web_demo).
// `npm run dev` proxies the API to a local `speechmesh serve` so the page can be edited live.
export default defineConfig({
  base: './',
  build: {
    outDir: '../../service/speechmesh/server/web',
    emptyOutDir: true,
    chunkSizeWarningLimit: 1024, // three.js alone is ~600 kB minified; one chunk is fine for a demo
  },
  server: {
    proxy: Object.fromEntries(
      ['/v1', '/readyz', '/docs', '/openapi.json'].map((path) => [path, process.env.SPEECHMESH_URL ?? 'http://127.0.0.1:8000']),
    ),
  },
});
