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
import { h } from '../dom.js';
import { hashQuery, currentPath } from '../router.js';
import { progressSentences, repetitionGoal } from '../plainwords.js';
import { exerciseFromPrescription, sessionStartResolver } from './live.js';

function linkEnded(main) {
  document.title = 'Link not valid · telearm';
  main.append(
    h('h1', 'This link does not work any more'),
    h('p.big', { 'data-denied': 'yes' }, 'It may have been mistyped, withdrawn or it has expired. Please ask your clinic for a new link.'),
  );
}

/** Summary, live URL and session-start lookup for the page, or null if access ended. */
async function load(params, ctx) {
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
  return { summary: await api.getPatientViewSummary(), liveUrl: api.patientViewLiveUrl(), resolveSessionStart: null };
}

export async function selfPage(main, params, ctx) {
  document.body.classList.add('patient-mode');
  const leave = () => document.body.classList.remove('patient-mode');
  document.title = 'My exercises · telearm';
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
  if (params.id) main.append(h('p.no-print', h('a', { href: `#/patients/${encodeURIComponent(params.id)}` }, '← Back to the physician view')));
  main.append(h('h1', `Hello, ${summary.name}`));
  const root = h('section.self-live', { 'aria-label': 'Your arm now' });
  main.append(root);
  const words = h('section.self-progress', { 'aria-labelledby': 'h-myprog' }, h('h2', { id: 'h-myprog' }, 'How you are doing'));
  for (const s of progressSentences(summary)) words.append(h('p.big', s));
  main.append(words);
  const live = mountLive(root, {
    liveUrl: data.liveUrl,
    side: summary.side || 'right',
    mode: 'patient',
    exercise: summary.exercise,
    repetitionGoal: repetitionGoal(summary.targetRepetitions),
    resolveSessionStart: data.resolveSessionStart,
    // the link was withdrawn or expired while the page was open
    onAccessEnded: params.id ? null : () => {
      ctx.viewer = null;
      main.replaceChildren();
      linkEnded(main);
    },
    checkAccess: params.id ? null : async () => (await api.patientViewer()) !== null,
  });
  return () => {
    live.dispose();
    leave();
  };
}
