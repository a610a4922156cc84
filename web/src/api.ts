// The REST client: every call under /api/v1, with the browser's session cookie or a pasted API key.
//
// Two ways to be signed in, both kept: a session cookie from POST /api/v1/login (name and
// password), sent by the browser itself; or an API key pasted on the login page, kept in
// sessionStorage (gone when the tab closes) and sent as X-API-Key.

import type { components } from "../generated/api";

export const API = "/api/v1";
const KEY_STORAGE = "paintlab.api_key";
// A browser session must send this header on requests that change something (server/sessions.py: against
// cross-site request forgery); sent on every call, it costs nothing.
const CSRF = { "X-Requested-With": "paintlab-dashboard" };

/** An error answer of the API: {"error": {"code", "message"}} with its HTTP status. */
export class ApiError extends Error {
  constructor(readonly status: number, readonly code: string, message: string) {
    super(message);
  }

  /** The server has no such route at all (an endpoint this server version does not have). */
  get unavailable(): boolean {
    return this.status === 404 && this.message.startsWith("no route");
  }
}

export function apiKey(): string | null {
  return sessionStorage.getItem(KEY_STORAGE);
}

export function setApiKey(key: string | null): void {
  if (key) sessionStorage.setItem(KEY_STORAGE, key);
  else sessionStorage.removeItem(KEY_STORAGE);
}

export function authHeaders(): Record<string, string> {
  const key = apiKey();
  return key ? { ...CSRF, "X-API-Key": key } : { ...CSRF };
}

export type Query = Record<string, string | number | string[] | null | undefined>;

export function url(path: string, query: Query = {}): string {
  const params = new URLSearchParams();
  for (const [name, value] of Object.entries(query)) {
    if (value === null || value === undefined || value === "") continue;
    for (const item of Array.isArray(value) ? value : [value]) params.append(name, String(item));
  }
  const qs = params.toString();
  return `${API}${path}${qs ? `?${qs}` : ""}`;
}

async function errorOf(response: Response): Promise<ApiError> {
  try {
    const body = await response.json();
    if (body && typeof body.error === "object") {
      return new ApiError(response.status, String(body.error.code), String(body.error.message));
    }
  } catch {
    // not JSON: a proxy's page, a dropped connection
  }
  return new ApiError(response.status, "http_error", `${response.status} ${response.statusText}`.trim());
}

/** One API call; resolves to the JSON body (null for 204), rejects with ApiError. */
export async function request<T>(method: string, path: string, options: { query?: Query; body?: unknown } = {}):
    Promise<T> {
  const headers: Record<string, string> = { Accept: "application/json", ...CSRF, ...authHeaders() };
  let body: string | undefined;
  if (options.body !== undefined) {
    headers["Content-Type"] = "application/json";
    body = JSON.stringify(options.body);
  }
  let response: Response;
  try {
    response = await fetch(url(path, options.query), { method, headers, body, credentials: "same-origin" });
  } catch (error) {
    throw new ApiError(0, "network", `cannot reach the server (${(error as Error).message})`);
  }
  if (!response.ok) throw await errorOf(response);
  if (response.status === 204) return null as T;
  return (await response.json()) as T;
}

export const get = <T>(path: string, query?: Query) => request<T>("GET", path, { query });
export const post = <T>(path: string, body?: unknown) => request<T>("POST", path, { body: body ?? {} });

/** What to tell the technician about a failed call. */
export function describe(error: unknown, what: string): string {
  if (error instanceof ApiError) {
    if (error.unavailable) return `${what}: not available on this server (${error.message})`;
    return `${what}: ${error.message}`;
  }
  return `${what}: ${(error as Error).message ?? String(error)}`;
}

// The shapes the dashboard reads: the API's own schemas, generated from its OpenAPI document into
// generated/api.d.ts by `npm run build` (scripts/api-types.mjs), so they cannot drift from the server.

export type Schemas = components["schemas"];
export type Me = Schemas["Me"];
export type Material = Schemas["MaterialPublic"];
export type MaterialPage = Schemas["MaterialPage"];
export type MaterialDetail = Schemas["MaterialDetail"];
export type FittedModel = Schemas["FittedModelPublic"];
export type Artifact = Schemas["ArtifactPublic"];
export type Rig = Schemas["RigPublic"];
export type RigPage = Schemas["RigPage"];
export type RigStatus = Schemas["RigStatus"];
export type Calibration = Schemas["CalibrationPublic"];
export type CalibrationPage = Schemas["CalibrationPage"];
export type CalibrationRun = Schemas["CalibrationRunPublic"];
export type CalibrationRunPage = Schemas["CalibrationRunPage"];
export type Measurement = Schemas["MeasurementPublic"];
export type MeasurementPage = Schemas["MeasurementPage"];
export type MeasurementDetail = Schemas["MeasurementDetail"];
export type MeasurementCreate = Schemas["MeasurementCreate"];
export type Job = Schemas["JobPublic"];
export type JobPage = Schemas["JobPage"];
export type JobDetail = Schemas["JobDetail"];
export type Variant = Schemas["VariantPublic"];
export type VariantPage = Schemas["VariantPage"];
export type VariantSummary = Schemas["VariantSummary"];
export type VariantResult = Schemas["VariantResult"];
export type VariantCreate = Schemas["VariantCreate"];
export type ChromaticityMap = Schemas["ChromaticityMap"];

export const del = <T>(path: string) => request<T>("DELETE", path);
