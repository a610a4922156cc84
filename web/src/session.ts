// Who is signed in: GET /api/v1/me with the cookie or the pasted key; sign-in and sign-out.

import { ApiError, type Me, get, post, setApiKey } from "./api";

let me: Me | null = null;

export function currentUser(): Me | null {
  return me;
}

/** The signed-in user, or null (no cookie, no key, or one the server no longer accepts). */
export async function whoAmI(): Promise<Me | null> {
  try {
    me = await get<Me>("/me");
  } catch (error) {
    if (!(error instanceof ApiError) || error.status !== 401) throw error;
    me = null;
  }
  return me;
}

/** POST /api/v1/login {name, password}: the server sets the session cookie. */
export async function signInWithPassword(name: string, password: string): Promise<Me> {
  setApiKey(null);
  await post("/login", { name, password });
  const user = await whoAmI();
  if (!user) throw new ApiError(401, "unauthenticated", "signed in, but the server does not accept the session");
  return user;
}

/** Keep the key for this tab and check it with the server. */
export async function signInWithKey(key: string): Promise<Me> {
  setApiKey(key.trim());
  try {
    const user = await whoAmI();
    if (!user) throw new ApiError(401, "unauthenticated", "the API key is not valid: unknown, revoked or expired");
    return user;
  } catch (error) {
    setApiKey(null);
    throw error;
  }
}

export async function signOut(): Promise<void> {
  setApiKey(null);
  try {
    await post("/logout");
  } catch {
    // no session cookie, or a server without /logout: the key is forgotten either way
  }
  me = null;
}

export function can(scope: string): boolean {
  return me?.scopes.includes(scope) ?? false;
}
