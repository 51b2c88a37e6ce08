// The admin token, for a server whose reads are private (`qbatch-server --private-reads`): asked
// for when a read is refused, kept for this tab only (sessionStorage, never in a URL), and sent
// as a bearer token with every read and with the event stream.

const KEY = 'qbatch-admin-token';

/** The headers that authorise a read: the bearer token if one was given, else none. */
export function authHeaders() {
  const token = sessionStorage.getItem(KEY);
  return token ? { Authorization: `Bearer ${token}` } : {};
}

/** Keeps `token` for this tab; an empty token forgets it. */
export function setToken(token) {
  if (token) sessionStorage.setItem(KEY, token);
  else sessionStorage.removeItem(KEY);
}
