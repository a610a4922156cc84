// Sign in: name and password (session cookie), or an API key pasted for this tab.

import { describe } from "../api";
import { h, notice } from "../dom";
import { navigate, type Params } from "../router";
import { signInWithKey, signInWithPassword } from "../session";

export function loginPage(root: HTMLElement, _params: Params, query: URLSearchParams): void {
  const next = query.get("next") || "/";
  const message = h("div", { id: "login-message" });
  const name = h("input", { id: "login-name", name: "name", autocomplete: "username", required: true });
  const password = h("input", { id: "login-password", name: "password", type: "password",
                                autocomplete: "current-password", required: true });
  const key = h("input", { id: "login-key", name: "key", autocomplete: "off", placeholder: "pl_...",
                           required: true });

  async function attempt(form: HTMLFormElement, how: () => Promise<unknown>, what: string): Promise<void> {
    const button = form.querySelector("button")!;
    button.disabled = true;
    message.replaceChildren();
    try {
      await how();
      navigate(next, { replace: true });
    } catch (error) {
      message.replaceChildren(notice("error", describe(error, what)));
    } finally {
      button.disabled = false;
    }
  }

  const passwordForm = h("form", { id: "login-form", class: "card" },
    h("h2", {}, "Sign in"),
    h("label", {}, "Name", name),
    h("label", {}, "Password", password),
    h("button", { type: "submit" }, "Sign in"));
  passwordForm.addEventListener("submit", (event) => {
    event.preventDefault();
    void attempt(passwordForm, () => signInWithPassword(name.value, password.value), "sign-in failed");
  });

  const keyForm = h("form", { id: "key-form", class: "card" },
    h("h2", {}, "Or use an API key"),
    h("p", { class: "hint" }, "A key from ", h("code", {}, "paintlab apikey create"),
      "; kept in this tab only, until it closes."),
    h("label", {}, "API key", key),
    h("button", { type: "submit" }, "Use key"));
  keyForm.addEventListener("submit", (event) => {
    event.preventDefault();
    void attempt(keyForm, () => signInWithKey(key.value), "the key was refused");
  });

  root.append(h("h1", { "data-title": "Sign in" }, "paintlab"), message, h("div", { class: "columns" }, passwordForm, keyForm));
  name.focus();
}
