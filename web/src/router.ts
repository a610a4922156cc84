// The page router: history-API paths (the server answers index.html for all of them), one page at a time.

export type Cleanup = () => void;
export type Params = Record<string, string>;
export type Page = (root: HTMLElement, params: Params, query: URLSearchParams) => Cleanup | void | Promise<Cleanup | void>;

interface RouteEntry {
  pattern: RegExp;
  names: string[];
  page: Page;
}

const routes: RouteEntry[] = [];
let cleanup: Cleanup | null = null;
let onChange: (path: string) => void = () => {};
let current = 0;

/** route("/materials/:id", page): register a page for a path pattern. */
export function route(path: string, page: Page): void {
  const names: string[] = [];
  const pattern = new RegExp("^" + path.replace(/:(\w+)/g, (_, name) => {
    names.push(name);
    return "([^/]+)";
  }) + "/?$");
  routes.push({ pattern, names, page });
}

export function navigate(href: string, { replace = false } = {}): void {
  if (replace) history.replaceState(null, "", href);
  else history.pushState(null, "", href);
  void render();
}

export async function render(): Promise<void> {
  const root = document.getElementById("page")!;
  const ticket = ++current;
  cleanup?.();
  cleanup = null;
  const path = location.pathname;
  onChange(path);
  for (const entry of routes) {
    const match = entry.pattern.exec(path);
    if (!match) continue;
    const params: Params = {};
    entry.names.forEach((name, i) => (params[name] = decodeURIComponent(match[i + 1])));
    root.replaceChildren();
    const result = await entry.page(root, params, new URLSearchParams(location.search));
    if (ticket === current) document.title = titleOf(root);
    if (ticket !== current) {
      if (result) result();  // the technician moved on while the page loaded
    } else if (result) {
      cleanup = result;
    }
    return;
  }
  root.replaceChildren(Object.assign(document.createElement("h1"), { textContent: "No such page" }));
  document.title = titleOf(root);
}

/** The tab's title names the page: its heading (or the heading's data-title), then the application. */
function titleOf(root: HTMLElement): string {
  const heading = root.querySelector("h1");
  const name = heading?.dataset.title ?? heading?.textContent?.trim();
  return name ? `${name} - paintlab` : "paintlab";
}

/** Start: links with data-route and the back button go through the router. */
export function start(changed: (path: string) => void): void {
  onChange = changed;
  document.addEventListener("click", (event) => {
    const a = (event.target as Element).closest?.("a[data-route]") as HTMLAnchorElement | null;
    if (!a || event.ctrlKey || event.metaKey || event.shiftKey || event.button !== 0) return;
    event.preventDefault();
    navigate(a.getAttribute("href")!);
  });
  window.addEventListener("popstate", () => void render());
  void render();
}
