import { fileURLToPath } from 'node:url';
import { defineConfig } from 'vite';

// The built app lands in web/dist, which telearm-server serves (and embeds in every
// build made after `npm run build`: server/build.rs). Relative asset URLs keep it working under any mount point.
// Two pages: index.html (the physician's app and the patient view, from the server) and
// app.html (the patient's app, which telearm-agent embeds and serves on 127.0.0.1).
export default defineConfig({
  base: './',
  build: {
    outDir: 'dist',
    emptyOutDir: true,
    sourcemap: false,
    chunkSizeWarningLimit: 800,
    rollupOptions: {
      input: {
        index: fileURLToPath(new URL('./index.html', import.meta.url)),
        app: fileURLToPath(new URL('./app.html', import.meta.url)),
      },
      output: {
        // three.js in its own long-cached chunk, loaded only by the 3D pages
        manualChunks: (id) => (id.includes('node_modules/three/') ? 'three' : undefined),
      },
    },
  },
  server: {
    // `npm run dev` proxies the API to a server on :8080 (TELEARM_SERVER overrides).
    proxy: {
      '/api': { target: process.env.TELEARM_SERVER || 'http://127.0.0.1:8080', ws: true, changeOrigin: false },
    },
  },
});
