import * as api from '../api.js';
import { h } from '../dom.js';
import { pt, ptError } from '../i18n.js';

export async function loginPage(main, _params, ctx) {
  document.title = pt('login.doctitle');
  const user = h('input', { id: 'username', name: 'username', autocomplete: 'username', required: true });
  const pass = h('input', { id: 'password', name: 'password', type: 'password', autocomplete: 'current-password', required: true });
  const err = h('p.error', { role: 'alert', hidden: true });
  const btn = h('button', { type: 'submit' }, pt('login.submit'));
  const form = h('form.card.login', {
    onsubmit: async (ev) => {
      ev.preventDefault();
      err.hidden = true;
      btn.disabled = true;
      try {
        const me = await api.login(user.value.trim(), pass.value);
        ctx.onLogin(me);
      } catch (e) {
        err.textContent = e.status === 401 ? pt('login.wrong') : ptError(e);
        err.hidden = false;
        pass.select();
      } finally {
        btn.disabled = false;
      }
    },
  },
  h('h1', 'telearm'),
  h('p', pt('login.intro')),
  h('label', { for: 'username' }, pt('login.username')), user,
  h('label', { for: 'password' }, pt('login.password')), pass,
  err, btn);
  main.append(form);
  user.focus();
}
