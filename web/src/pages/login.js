import * as api from '../api.js';
import { h } from '../dom.js';

export async function loginPage(main, _params, ctx) {
  document.title = 'Log in · telearm';
  const user = h('input', { id: 'username', name: 'username', autocomplete: 'username', required: true });
  const pass = h('input', { id: 'password', name: 'password', type: 'password', autocomplete: 'current-password', required: true });
  const err = h('p.error', { role: 'alert', hidden: true });
  const btn = h('button', { type: 'submit' }, 'Log in');
  const form = h('form.card.login', {
    onsubmit: async (ev) => {
      ev.preventDefault();
      err.hidden = true;
      btn.disabled = true;
      try {
        const me = await api.login(user.value.trim(), pass.value);
        ctx.onLogin(me);
      } catch (e) {
        err.textContent = e.status === 401 ? 'Wrong user name or password.' : e.message;
        err.hidden = false;
        pass.select();
      } finally {
        btn.disabled = false;
      }
    },
  },
  h('h1', 'telearm'),
  h('p', 'Log in to follow your patients or your own exercises.'),
  h('label', { for: 'username' }, 'User name'), user,
  h('label', { for: 'password' }, 'Password'), pass,
  err, btn);
  main.append(form);
  user.focus();
}
