// App shell: who is logged in, the navigation, and the routes.
import './style.css';
import * as api from './api.js';
import { h, errorBox } from './dom.js';
import { matchRoute, currentPath, go } from './router.js';
import { loginPage } from './pages/login.js';
import { patientsPage } from './pages/patients.js';
import { patientPage } from './pages/patient.js';
import { reportPage } from './pages/report.js';
import { translator, pt, physicianLanguage, setPhysicianLanguage, LANGUAGES } from './i18n.js';

// Pages with the 3D view load three.js on demand (a separate chunk), so the login page and
// the patient list stay small and fast.
const livePage = lazy(() => import('./pages/live.js'), 'livePage');
const sessionPage = lazy(() => import('./pages/session.js'), 'sessionPage');
const selfPage = lazy(() => import('./pages/self.js'), 'selfPage');

function lazy(load, name) {
  return async (...args) => (await load())[name](...args);
}

const ROUTES = [
  ['/login', loginPage, null],
  ['/patients', patientsPage, 'physician'],
  ['/patients/:id', patientPage, 'physician'],
  ['/patients/:id/live', livePage, 'physician'],
  ['/patients/:id/report', reportPage, 'physician'],
  ['/patients/:id/tablet', selfPage, 'physician'],
  ['/sessions/:id', sessionPage, 'physician'],
  // the patient view: no account; the page opens the link's session itself (pages/self.js)
  ['/me', selfPage, null],
];

const ctx = { user: null, cleanup: null };
window.__telearm = window.__telearm || {};

api.setUnauthorizedHandler(() => {
  ctx.user = null;
  if (!currentPath().startsWith('/login')) go('/login');
});

function home() {
  return '/patients';
}

const isPatientView = () => currentPath().split('?')[0] === '/me';

/** English / Español for the physician's app: remembered in this browser, the page re-rendered. */
function physicianLanguageSwitch() {
  const lang = physicianLanguage();
  return h('div.lang-switch', { role: 'group', 'aria-label': pt('app.language') },
    LANGUAGES.map((l) => h('button.link', {
      type: 'button', lang: l, 'aria-pressed': l === lang ? 'true' : 'false', 'data-ui-lang': l,
      onclick: () => {
        if (l === physicianLanguage()) return;
        setPhysicianLanguage(l);
        route();
      },
    }, l === 'es' ? 'Español' : 'English')));
}

const nav = () => document.getElementById('nav');

function renderNav() {
  const nav = document.getElementById('nav');
  nav.replaceChildren();
  if (isPatientView()) {
    if (!ctx.viewer) return;
    const t = translator(ctx.viewer.language || 'en');
    nav.append(h('span.who', ctx.viewer.name), h('button.link', {
      type: 'button',
      onclick: async () => {
        try {
          await api.patientViewLogout();
        } finally {
          ctx.viewer = null;
          if (ctx.cleanup) ctx.cleanup();
          ctx.cleanup = null;
          renderNav();
          document.getElementById('main').replaceChildren(h('h1', t('left.title')), h('p.big', t('left.body')));
        }
      },
    }, t('logout')));
    return;
  }
  const skip = document.querySelector('a.skip');
  if (skip) skip.textContent = pt('app.skip');
  if (!ctx.user) {
    nav.append(physicianLanguageSwitch());
    return;
  }
  const items = [];
  if (ctx.user.role !== 'patient') items.push(h('a', { href: '#/patients' }, pt('app.nav.patients')));
  items.push(h('span.who', ctx.user.name));
  items.push(
    h('button.link', {
      type: 'button',
      onclick: async () => {
        try {
          await api.logout();
        } finally {
          ctx.user = null;
          renderNav();
          go('/login');
        }
      },
    }, pt('app.nav.logout')),
  );
  items.push(physicianLanguageSwitch());
  nav.append(...items);
}

async function route() {
  const main = document.getElementById('main');
  if (ctx.cleanup) {
    try {
      ctx.cleanup();
    } catch (e) {
      console.warn('cleanup failed', e);
    }
    ctx.cleanup = null;
  }
  const path = currentPath();
  if (path === '/') return go(ctx.user ? home() : '/login');
  for (const [pattern, page, role] of ROUTES) {
    const params = matchRoute(pattern, path);
    if (!params) continue;
    if (role && !ctx.user) return go('/login');
    main.replaceChildren();
    // the physician's language; the patient view (self.js) sets the patient's own
    if (!isPatientView()) {
      document.documentElement.lang = physicianLanguage();
      nav().setAttribute('aria-label', pt('app.nav'));
    }
    document.body.dataset.page = pattern;
    document.body.dataset.ready = 'no';
    try {
      const cleanup = await page(main, params, ctx);
      ctx.cleanup = typeof cleanup === 'function' ? cleanup : null;
    } catch (e) {
      if (e.status === 401) return;
      main.replaceChildren(h('h1', e.status === 404 || e.status === 403 ? pt('app.notfound') : pt('app.error')), e.status === 0 ? h('p.error', { role: 'alert' }, pt('app.error.network')) : errorBox(e));
      document.body.dataset.error = String(e.status ?? 'client');
    }
    document.body.dataset.ready = 'yes';
    renderNav();
    return;
  }
  document.documentElement.lang = physicianLanguage();
  main.replaceChildren(h('h1', pt('app.notfound')), h('p', h('a', { href: '#/' }, pt('app.backstart'))));
  renderNav();
}

ctx.onLogin = (user) => {
  ctx.user = user;
  renderNav();
  go(home());
};

async function start() {
  // a patient's device has no physician login to look for
  if (!isPatientView()) {
    try {
      ctx.user = await api.me();
    } catch (e) {
      ctx.user = null;
    }
  }
  window.addEventListener('hashchange', route);
  await route();
}

start();
