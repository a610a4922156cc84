// The dashboard: a bar of pages, sign-in first, then the page of the path.

import "./style.css";
import { describe } from "./api";
import { h, link, notice } from "./dom";
import { calibrationPage } from "./pages/calibration";
import { colourEditorPage, editorIndexPage } from "./pages/colour-editor";
import { comparePage } from "./pages/compare";
import { jobPage, jobsPage } from "./pages/jobs";
import { loginPage } from "./pages/login";
import { materialPage } from "./pages/material";
import { materialsPage } from "./pages/materials";
import { measurementPage } from "./pages/measurement";
import { rigPage, rigsPage } from "./pages/rigs";
import { navigate, type Page, route, start } from "./router";
import { currentUser, signOut, whoAmI } from "./session";

const NAV: [string, string][] = [["/rigs", "Rigs"], ["/jobs", "Jobs"], ["/materials", "Materials"],
  ["/editor", "Colour editor"]];

/** A page that needs a signed-in user: otherwise to the login page, and back here after. */
function signedIn(page: Page): Page {
  return async (root, params, query) => {
    let user = currentUser();
    if (!user) {
      try {
        user = await whoAmI();
      } catch (error) {
        root.append(notice("error", describe(error, "cannot reach the server")));
        return;
      }
    }
    if (!user) {
      navigate(`/login?next=${encodeURIComponent(location.pathname + location.search)}`, { replace: true });
      return;
    }
    drawBar(location.pathname);
    return page(root, params, query);
  };
}

function drawBar(path: string): void {
  const bar = document.getElementById("bar")!;
  const user = currentUser();
  const out = h("button", { type: "button", id: "sign-out" }, "Sign out");
  out.addEventListener("click", async () => {
    await signOut();
    navigate("/login");
  });
  bar.replaceChildren(h("nav", {}, h("strong", { class: "brand" }, "paintlab"),
    ...NAV.map(([href, name]) => {
      const a = link(href, name);
      if (path.startsWith(href)) a.classList.add("current");
      return a;
    }),
    user ? h("span", { id: "whoami", class: "user" }, `${user.user} (${user.role})`) : null, user ? out : null));
}

route("/login", loginPage);
route("/", signedIn(rigsPage));
route("/rigs", signedIn(rigsPage));
route("/rigs/:id", signedIn(rigPage));
route("/calibrations/:id", signedIn(calibrationPage));
route("/measurements/:id", signedIn(measurementPage));
route("/jobs", signedIn(jobsPage));
route("/jobs/:id", signedIn(jobPage));
route("/materials", signedIn(materialsPage));
route("/materials/:id", signedIn(materialPage));
route("/materials/:id/edit", signedIn(colourEditorPage));
route("/editor", signedIn(editorIndexPage));
route("/compare", signedIn(comparePage));
start((path) => drawBar(path));
