// Server-Sent Events read over fetch, so a pasted API key can be sent as a header (EventSource cannot),
// with the stream resumed from the last event's id after a drop (GET /api/v1/events?last_event_id=N).

import { ApiError, authHeaders, url } from "./api";

export interface StreamEvent {
  id: number | null;
  type: string;
  data: Record<string, unknown>;
}

export interface Subscription {
  close(): void;
}

export interface StreamHandlers {
  onEvent(event: StreamEvent): void;
  /** The stream's state for the page: "live", "reconnecting", or an error text that ends it. */
  onStatus?(status: string, error?: ApiError): void;
}

/** Parse SSE text blocks; returns the events of the complete blocks and the unfinished rest. */
export function parseEvents(text: string): { events: StreamEvent[]; rest: string } {
  const events: StreamEvent[] = [];
  const blocks = text.replace(/\r\n?/g, "\n").split("\n\n");
  const rest = blocks.pop() ?? "";
  for (const block of blocks) {
    let type = "message";
    let id: number | null = null;
    const data: string[] = [];
    for (const line of block.split("\n")) {
      if (!line || line.startsWith(":")) continue;
      const colon = line.indexOf(":");
      const field = colon < 0 ? line : line.slice(0, colon);
      const value = colon < 0 ? "" : line.slice(colon + 1).replace(/^ /, "");
      if (field === "event") type = value;
      else if (field === "id" && /^\d+$/.test(value)) id = Number(value);
      else if (field === "data") data.push(value);
    }
    if (data.length === 0) continue;
    let parsed: Record<string, unknown>;
    try {
      const value = JSON.parse(data.join("\n"));
      parsed = value && typeof value === "object" ? value : { value };
    } catch {
      parsed = { text: data.join("\n") };
    }
    events.push({ id, type, data: parsed });
  }
  return { events, rest };
}

/** Follow the channels (e.g. ["measurement:3", "rig:1"]) until close(); reconnects with backoff. */
export function subscribe(channels: string[], handlers: StreamHandlers, lastEventId: number | null = null):
    Subscription {
  let closed = false;
  let controller: AbortController | null = null;
  let last = lastEventId;
  let delayMs = 500;

  async function run(): Promise<void> {
    while (!closed) {
      controller = new AbortController();
      try {
        const response = await fetch(url("/events", { channels: channels.join(","), last_event_id: last }), {
          headers: { Accept: "text/event-stream", ...authHeaders() }, credentials: "same-origin",
          signal: controller.signal,
        });
        if (!response.ok || !response.body) {
          let error = new ApiError(response.status, "http_error", `${response.status} ${response.statusText}`);
          try {
            const body = await response.json();
            error = new ApiError(response.status, String(body.error.code), String(body.error.message));
          } catch {
            // keep the status line
          }
          if (response.status >= 400 && response.status < 500) {
            handlers.onStatus?.(error.unavailable ? "live events are not available on this server" :
              `live events refused: ${error.message}`, error);
            return;
          }
          throw error;
        }
        handlers.onStatus?.("live");
        delayMs = 500;
        const reader = response.body.pipeThrough(new TextDecoderStream()).getReader();
        let buffer = "";
        for (;;) {
          const { value, done } = await reader.read();
          if (done) break;
          const parsed = parseEvents(buffer + value);
          buffer = parsed.rest;
          for (const event of parsed.events) {
            if (event.id !== null) last = event.id;
            handlers.onEvent(event);
          }
        }
      } catch (error) {
        if (closed) return;
        void error;
      }
      if (closed) return;
      handlers.onStatus?.("reconnecting");
      await new Promise((resolve) => setTimeout(resolve, delayMs));
      delayMs = Math.min(delayMs * 2, 10_000);
    }
  }

  void run();
  return {
    close() {
      closed = true;
      controller?.abort();
    },
  };
}
