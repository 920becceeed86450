// The page's entry point: the token prompt, the hash router and the sections.
import { ApiError, get, setToken, token } from "./api.js";
import { showScenario, showScenarios } from "./scenarios.js";
import { showJob, showJobs } from "./jobs.js";
import { showReports } from "./reports.js";

// What the browser tests (and curious people) can read: the latest view's state.
window.anatomapUI = { ready: false, view: null };

const $ = (id) => document.getElementById(id);
let openapi = null;
let leave = null; // the current view's cleanup (closes its event stream)

async function checkAccess() {
  try {
    openapi = await get("/openapi.json");
    return true;
  } catch (err) {
    if (err instanceof ApiError && err.status === 401) return false;
    throw err;
  }
}

function showLogin(message) {
  $("view").hidden = true;
  $("view").replaceChildren();
  $("nav").hidden = true;
  $("boot").hidden = true;
  $("login").hidden = false;
  $("login-error").textContent = message || "";
  $("token").focus();
}

async function boot() {
  try {
    if (!(await checkAccess())) {
      showLogin(token() ? "The stored token was refused; enter it again." : "");
      return;
    }
  } catch (err) {
    $("boot").textContent = `The server did not answer: ${err.message}`;
    return;
  }
  $("login").hidden = true;
  $("boot").hidden = true;
  $("nav").hidden = false;
  $("signout").hidden = !token();
  $("view").hidden = false;
  window.anatomapUI.ready = true;
  route();
}

$("login-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  setToken($("token").value.trim());
  $("token").value = "";
  if (await checkAccess().catch(() => false)) boot();
  else {
    setToken("");
    showLogin("That token was refused.");
  }
});

$("signout").addEventListener("click", () => {
  setToken("");
  location.hash = "#/scenarios";
  location.reload();
});

window.addEventListener("anatomap:unauthorized", () => {
  if (leave) leave();
  leave = null;
  window.anatomapUI.ready = false;
  showLogin("The server asked for a token again.");
});

function route() {
  if (!window.anatomapUI.ready) return;
  if (leave) leave();
  leave = null;
  const [where, query] = location.hash.replace(/^#\/?/, "").split("?");
  const parts = (where || "scenarios").split("/").map(decodeURIComponent);
  const [section, id] = parts;
  for (const a of document.querySelectorAll("#nav a")) {
    if (a.dataset.section === section) a.setAttribute("aria-current", "page");
    else a.removeAttribute("aria-current");
  }
  const view = $("view");
  view.replaceChildren();
  const ctx = { view, openapi };
  let shown;
  if (section === "scenarios" && id) shown = showScenario(ctx, id);
  else if (section === "jobs" && id) shown = showJob(ctx, id);
  else if (section === "jobs") shown = showJobs(ctx, new URLSearchParams(query || ""));
  else if (section === "reports") shown = showReports(ctx);
  else shown = showScenarios(ctx);
  Promise.resolve(shown)
    .then((cleanup) => {
      leave = typeof cleanup === "function" ? cleanup : null;
    })
    .catch((err) => {
      const p = document.createElement("p");
      p.className = "error";
      p.setAttribute("role", "alert");
      p.textContent = err.message;
      view.append(p);
    });
}

window.addEventListener("hashchange", route);
window.addEventListener("load", boot);
