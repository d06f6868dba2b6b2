// Where the page's token comes from: ?token= in its URL (what `serve` prints, and its QR code),
// else the one kept in localStorage from an earlier pairing, else the operator types the
// pairing code `serve` / `mirrorlimb pair` printed and POST /api/pair exchanges it for the
// token (the one API route that needs none). Wrong codes all get the same answer; after 5 in
// a minute the daemon refuses with 429 and says how long to wait.

const KEY = 'mirrorlimb.token';
const DIGITS = 6;

export function storedToken() {
  try { return localStorage.getItem(KEY) || ''; } catch { return ''; }
}

export function storeToken(token) {
  try { localStorage.setItem(KEY, token); } catch { /* private mode: the URL still works */ }
}

export function forgetToken() {
  try { localStorage.removeItem(KEY); } catch { /* nothing kept */ }
}

/** POST /api/pair {code} -> the token; throws with the daemon's message otherwise. */
export async function exchangeCode(code) {
  const r = await fetch('/api/pair', {
    method: 'POST',
    headers: { 'Content-Type': 'application/json' },
    body: JSON.stringify({ code }),
    cache: 'no-store',
  });
  const json = await r.json().catch(() => ({}));
  if (!r.ok || typeof json.token !== 'string') throw new Error(json.error || `HTTP ${r.status}`);
  return json.token;
}

/** Show the code form (section#pairing) until a code is exchanged; resolves to the token. */
function askForCode() {
  const $ = (id) => document.getElementById(id);
  const section = $('pairing');
  const form = $('pair-form');
  const input = $('pair-code');
  const error = $('pair-error');
  const button = $('pair-submit');
  document.body.dataset.pairing = 'true';
  section.hidden = false;
  input.focus();
  return new Promise((resolve) => {
    form.addEventListener('submit', async (ev) => {
      ev.preventDefault();
      const code = input.value.replace(/\D/g, '');
      if (code.length !== DIGITS) {
        error.textContent = `The code has ${DIGITS} digits.`;
        return;
      }
      button.disabled = true;
      error.textContent = '';
      try {
        const token = await exchangeCode(code);
        storeToken(token);
        section.hidden = true;
        document.body.dataset.pairing = 'false';
        resolve(token);
      } catch (err) {
        error.textContent = err.message;
        input.value = '';
        input.focus();
      } finally {
        button.disabled = false;
      }
    });
  });
}

/**
 * The token to use and where it came from ('url', 'storage' or 'pairing').
 * A token in the URL is also kept, so the short URL works on the next visit.
 */
export async function obtainToken(params) {
  const fromUrl = params.get('token');
  if (fromUrl) {
    storeToken(fromUrl);
    return { token: fromUrl, source: 'url' };
  }
  const kept = storedToken();
  if (kept) return { token: kept, source: 'storage' };
  return { token: await askForCode(), source: 'pairing' };
}
