// The patient's own page: their arm live with the current exercise's target zone and
// repetition count, and their progress in plain words. Large type, high contrast, touch
// targets for a tablet.
//
// Two ways in (docs/web.md, "Patient view"):
// - `#/me?link=TOKEN`, the link a physician made for the patient: the token is exchanged
//   for this browser's patient-view session (cookie), then removed from the address bar;
//   `#/me` keeps working until the session or the link ends. Everything comes from the
//   /patient-view/* routes, which only ever show the link's patient.
// - `#/patients/:id/tablet`, a physician showing the same page on a clinic tablet.
import * as api from '../api.js';
import { mountLive } from '../live.js';
import { h, announce } from '../dom.js';
import { hashQuery, currentPath } from '../router.js';
import { progressSentences, repetitionGoal } from '../plainwords.js';
import { exerciseFromPrescription, sessionStartResolver } from './live.js';
import { translator, LANGUAGES } from '../i18n.js';

/** The 11 QuickDASH items (official wording, src/i18n) with their answer scales. */
export const QUICKDASH_ITEMS = [
  ['qd.q1', 'qd.a.difficulty'], ['qd.q2', 'qd.a.difficulty'], ['qd.q3', 'qd.a.difficulty'], ['qd.q4', 'qd.a.difficulty'],
  ['qd.q5', 'qd.a.difficulty'], ['qd.q6', 'qd.a.difficulty'], ['qd.q7', 'qd.a.social'], ['qd.q8', 'qd.a.limited'],
  ['qd.q9', 'qd.a.severity'], ['qd.q10', 'qd.a.severity'], ['qd.q11', 'qd.a.sleep'],
];

function linkEnded(main, t = translator('en')) {
  document.title = 'Link not valid · telearm';
  main.append(
    h('h1', t('link.title')),
    h('p.big', { 'data-denied': 'yes' }, t('link.body')),
  );
}

/** Summary, live URL and session-start lookup for the page, or null if access ended. */
async function load(params, ctx) {
  await api.getExercises().catch(() => null);
  if (params.id) {
    const p = await api.getPatient(params.id);
    const [pres, progress, sessions] = await Promise.all([
      api.getPrescription(params.id).catch(() => null),
      api.getProgress(params.id).catch(() => null),
      api.listSessions(params.id).catch(() => []),
    ]);
    return {
      summary: api.viewSummaryFromPhysicianData(p, pres, progress, sessions, exerciseFromPrescription(pres)),
      liveUrl: api.liveUrl(params.id),
      resolveSessionStart: sessionStartResolver(params.id),
    };
  }
  const { link } = hashQuery(currentPath());
  if (link) {
    try {
      await api.openPatientLink(link);
    } catch (e) {
      if (e.status === 401) return null;
      throw e;
    }
    // the token leaves the address bar and the history; #/me carries on with the cookie
    history.replaceState(null, '', '#/me');
  }
  const viewer = await api.patientViewer();
  if (!viewer) return null;
  ctx.viewer = viewer;
  const summary = await api.getPatientViewSummary();
  viewer.language = summary.language;
  return { summary, liveUrl: api.patientViewLiveUrl(), resolveSessionStart: null };
}

export async function selfPage(main, params, ctx) {
  document.body.classList.add('patient-mode');
  const leave = () => document.body.classList.remove('patient-mode');
  let data;
  try {
    data = await load(params, ctx);
  } catch (e) {
    if (e.status === 401 && !params.id) data = null;
    else throw e;
  }
  if (!data) {
    ctx.viewer = null;
    linkEnded(main);
    return leave;
  }
  const { summary } = data;
  const lang = summary.language;
  const t = translator(lang);
  document.title = t('page.title');
  document.documentElement.lang = lang;
  if (params.id) main.append(h('p.no-print', h('a', { href: `#/patients/${encodeURIComponent(params.id)}` }, t('back.physician'))));
  main.append(h('div.self-head', h('h1', t('hello', { name: summary.name })), params.id ? null : languageSwitch(lang, t)));
  if (!params.id && summary.painAfterMissing) main.append(painForm(t));
  const root = h('section.self-live', { 'aria-label': t('section.live') });
  main.append(root);
  const words = h('section.self-progress', { 'aria-labelledby': 'h-myprog' }, h('h2', { id: 'h-myprog' }, t('section.progress')));
  for (const s of progressSentences(summary, lang)) words.append(h('p.big', s));
  for (const e of summary.exercises.filter((x) => x.prescribed && x.sets && x.repetitions)) {
    words.append(h('p.big.plan', { 'data-exercise': e.exercise }, t('ex.plan', { sets: e.sets, reps: e.repetitions })));
    break;
  }
  main.append(words);
  if (!params.id && summary.quickdashDue) main.append(quickDashForm(t));
  const live = mountLive(root, {
    liveUrl: data.liveUrl,
    side: summary.side || 'right',
    mode: 'patient',
    lang,
    exercise: summary.exercise,
    repetitionGoal: repetitionGoal(summary.targetRepetitions, t),
    resolveSessionStart: data.resolveSessionStart,
    // the link was withdrawn or expired while the page was open
    onAccessEnded: params.id ? null : () => {
      ctx.viewer = null;
      main.replaceChildren();
      linkEnded(main, t);
    },
    checkAccess: params.id ? null : async () => (await api.patientViewer()) !== null,
  });
  return () => {
    live.dispose();
    leave();
  };
}

/** English / Español: saved on the server (the patient's language), then the page reloads. */
function languageSwitch(lang, t) {
  return h('div.lang-switch', { role: 'group', 'aria-label': t('lang.label') },
    LANGUAGES.map((l) => h('button', {
      type: 'button', lang: l, 'aria-pressed': l === lang ? 'true' : 'false', 'data-lang': l,
      onclick: async () => {
        if (l === lang) return;
        await api.postLanguage(l);
        window.dispatchEvent(new HashChangeEvent('hashchange'));
      },
    }, l === 'en' ? t('lang.en') : t('lang.es'))));
}

/** Pain 0-10 (numeric rating scale) after the last session, when the patient has not given it. */
function painForm(t) {
  const msg = h('p', { role: 'status' });
  let chosen = null;
  const buttons = Array.from({ length: 11 }, (_, i) => h('button.pain-n', {
    type: 'button', 'aria-pressed': 'false', 'data-score': i,
    onclick: (ev) => {
      chosen = i;
      for (const b of buttons) b.setAttribute('aria-pressed', b === ev.currentTarget ? 'true' : 'false');
    },
  }, String(i)));
  const card = h('section.self-card.pain', { 'aria-labelledby': 'h-pain' },
    h('h2', { id: 'h-pain' }, t('pain.after')), h('p.big', t('pain.help')),
    h('div.pain-scale', { role: 'group', 'aria-label': t('pain.title') }, buttons),
    h('button.big-button', {
      type: 'button', 'data-action': 'pain-send',
      onclick: async () => {
        if (chosen === null) {
          msg.textContent = t('pain.choose');
          return;
        }
        try {
          await api.postPain('after', chosen);
          card.replaceChildren(h('p.big.ok', { 'data-saved': 'pain' }, t('pain.thanks')));
          announce(t('pain.thanks'));
        } catch (e) {
          msg.textContent = e.message;
        }
      },
    }, t('pain.send')), msg);
  return card;
}

/** QuickDASH: 11 items, 1-5 each; the server scores it (at least 10 answered). */
function quickDashForm(t) {
  const msg = h('p.error', { role: 'alert' });
  const items = QUICKDASH_ITEMS.map(([q, scale], i) => {
    const labels = t(scale).split('|');
    return h('fieldset.qd-item', { 'data-item': i + 1 },
      h('legend', `${i + 1}. ${t(q)}`),
      h('div.qd-scale', labels.map((label, k) => h('label.qd-answer',
        h('input', { type: 'radio', name: `qd-${i + 1}`, value: k + 1 }), h('span.qd-n', String(k + 1)), ' ', label))));
  });
  const card = h('section.self-card.quickdash', { 'aria-labelledby': 'h-qd' },
    h('h2', { id: 'h-qd' }, t('qd.title')), h('p.big', t('qd.intro')), h('p', t('qd.intro2')));
  card.append(h('form.qd', {
    onsubmit: async (ev) => {
      ev.preventDefault();
      const answers = QUICKDASH_ITEMS.map((_, i) => {
        const c = ev.currentTarget.querySelector(`input[name="qd-${i + 1}"]:checked`);
        return c ? Number(c.value) : null;
      });
      if (answers.filter((x) => x !== null).length < 10) {
        msg.textContent = t('qd.need10');
        return;
      }
      try {
        const r = await api.postQuickDash(answers);
        const text = t('qd.thanks', { score: Math.round(r.score * 10) / 10 });
        card.replaceChildren(h('p.big.ok', { 'data-saved': 'quickdash', 'data-score': r.score }, text));
        announce(text);
      } catch (e) {
        msg.textContent = e.message;
      }
    },
  }, items, msg, h('button.big-button', { type: 'submit' }, t('qd.send'))));
  return card;
}
