// The participant's page: show a query's two clips, send the answer, repeat until done.
// Plain JavaScript, no build step; everything it needs is served by the study server.
"use strict";

(function () {
  // The link's token moves at once out of the address bar (history, bookmarks, screenshots,
  // a shared screen) into this tab's session storage, which a reload keeps.
  const token = (function () {
    const params = new URLSearchParams(window.location.search);
    const fromLink = params.get("token");
    try {
      if (!fromLink) return window.sessionStorage.getItem("torchpref-token") || "";
      window.sessionStorage.setItem("torchpref-token", fromLink);
      params.delete("token");
      const rest = params.toString();
      window.history.replaceState(null, "", window.location.pathname + (rest ? `?${rest}` : "") + window.location.hash);
    } catch (err) {
      // no session storage (a locked-down browser): keep the token in the address
    }
    return fromLink || "";
  })();
  const $ = (id) => document.getElementById(id);
  const app = $("app");
  const videos = { left: $("left-video"), right: $("right-video") };
  const buttons = { left: $("btn-left"), right: $("btn-right"), same: $("btn-same") };
  const replayButton = $("btn-replay");
  const status = $("status");
  const VIEWS = ["loading", "intro", "query-view", "preparing", "done", "error"];
  const NARROW = window.matchMedia("(max-width: 40rem)"); // style.css stacks the clips there
  const helpButton = $("btn-help");
  const startButton = $("btn-start");
  const startedKey = `torchpref-started:${token}`;

  let current = null; // the query shown: {query, left, right, answered, total, answers}
  let busy = false; // a request for the shown query is in flight
  let loadSeq = 0; // drops stale /api/query responses
  let pollTimer = null;
  let stopped = false; // a fatal state (link revoked, done): no more requests
  let started = false; // the participant has read the instructions (or answered before)
  let waiting = null; // a query that arrived while the instructions were shown
  try {
    started = window.sessionStorage.getItem(startedKey) === "1";
  } catch (_) {
    started = false;
  }

  const sleep = (ms) => new Promise((resolve) => setTimeout(resolve, ms));
  const backoff = (attempt) => Math.min(10000, 500 * 2 ** attempt) * (0.8 + 0.4 * Math.random());

  function show(view) {
    for (const id of VIEWS) $(id).hidden = id !== view;
    app.dataset.state = view === "query-view" ? "query" : view;
  }

  function setStatus(message) {
    status.textContent = message || "";
  }

  function setBusy(value) {
    busy = value;
    for (const b of Object.values(buttons)) b.disabled = value;
  }

  function setProgress(answered, total) {
    if (typeof answered !== "number" || typeof total !== "number" || total <= 0) return;
    const bar = $("progress");
    bar.max = total;
    bar.value = Math.min(answered, total);
    $("progress-text").textContent = `${answered} of ${total}`;
  }

  function api(path, options) {
    const headers = { Authorization: `Bearer ${token}` };
    if (options && options.body) headers["Content-Type"] = "application/json";
    return fetch(path, { cache: "no-store", credentials: "omit", ...options, headers });
  }

  async function errorText(response) {
    try {
      const body = await response.json();
      if (body && typeof body.error === "string") return body.error;
    } catch (_) {
      /* not JSON */
    }
    return `the server answered ${response.status}`;
  }

  async function fatal(response) {
    stopped = true;
    clearTimeout(pollTimer);
    pauseVideos();
    setStatus("");
    const why = response ? await errorText(response) : "this link has no token";
    const revoked = response && response.status === 403;
    $("error-text").textContent = revoked
      ? `This link was revoked by the study's organisers (${why}). Your earlier answers are kept.`
      : `This link is not valid (${why}).`;
    document.querySelector(".progress-row").hidden = true;
    show("error");
  }

  // ---- queries ------------------------------------------------------------------------------
  async function loadQuery() {
    if (stopped) return;
    clearTimeout(pollTimer);
    const seq = ++loadSeq;
    for (let attempt = 0; ; attempt++) {
      let response = null;
      try {
        response = await api("/api/query");
      } catch (_) {
        response = null; // network error: retry
      }
      if (seq !== loadSeq || stopped) return;
      if (response && (response.status === 401 || response.status === 403)) return fatal(response);
      if (response && response.ok) {
        let body;
        try {
          body = await response.json();
        } catch (_) {
          body = null;
        }
        if (seq !== loadSeq) return;
        if (body) return handleQuery(body);
      }
      const why = response ? `the server answered ${response.status}` : "no connection";
      const wait = backoff(attempt);
      setStatus(`Could not load the next question (${why}); retrying in ${Math.ceil(wait / 1000)} s…`);
      await sleep(wait);
      if (seq !== loadSeq) return;
    }
  }

  function handleQuery(body) {
    setProgress(body.answered, body.total);
    if (!started && !body.done && body.answered === 0) {
      waiting = body; // the first visit: the instructions come first
      showIntro("Start");
      return;
    }
    started = true;
    if (body.done) {
      stopped = true;
      pauseVideos();
      setStatus("");
      $("done-text").textContent = `Thank you — all ${body.answered} answers are saved.`;
      delete app.dataset.query;
      show("done");
      return;
    }
    if (body.preparing) {
      pauseVideos();
      delete app.dataset.query;
      $("preparing-note").textContent = body.problem ? `(${body.problem})` : "";
      show("preparing");
      const wait = Math.max(100, Number(body.retry_after_ms) || 1000);
      pollTimer = setTimeout(loadQuery, wait);
      return;
    }
    showQuery(body);
  }

  // ---- instructions -------------------------------------------------------------------------
  async function loadInstructions() {
    for (let attempt = 0; attempt < 5; attempt++) {
      try {
        const response = await api("/api/instructions");
        if (response.ok) {
          const body = await response.json();
          $("instructions-text").innerHTML = body.html || ""; // made from escaped Markdown by the server
          const legend = $("legend");
          legend.textContent = body.legend || "";
          legend.hidden = !body.legend;
          helpButton.hidden = false;
          return;
        }
      } catch (_) {
        /* retry */
      }
      await sleep(backoff(attempt));
    }
  }

  let before = null; // the view the help button left
  function showIntro(label) {
    pauseVideos();
    before = app.dataset.state === "intro" ? before : app.dataset.state;
    startButton.textContent = label;
    show("intro");
    startButton.focus();
  }

  function leaveIntro() {
    if (!started) {
      started = true;
      try {
        window.sessionStorage.setItem(startedKey, "1");
      } catch (_) {
        /* private mode: asked again after a reload, no harm */
      }
    }
    if (waiting) {
      const body = waiting;
      waiting = null;
      handleQuery(body);
    } else if (before === "query" && current) {
      show("query-view");
      playBoth();
    } else if (before) {
      show(before === "query" ? "query-view" : before);
    }
  }

  // ---- sides and keys: "left"/"right" to the server; on a phone the clips are top and bottom
  function label() {
    const narrow = NARROW.matches;
    for (const el of document.querySelectorAll("[data-wide]")) {
      el.textContent = narrow ? el.dataset.narrow : el.dataset.wide;
    }
  }

  let KEYS = {};
  function assignKeys(withSame) {
    // number keys in the order of the buttons: 1 | 2 | 3 with "about the same", else 1 | 2
    const order = withSame ? ["left", "same", "right"] : ["left", "right"];
    KEYS = { ArrowLeft: "left", ArrowRight: "right", ArrowDown: "same", ArrowUp: "left" };
    order.forEach((answer, i) => {
      KEYS[String(i + 1)] = answer;
      buttons[answer].querySelector("kbd.num").textContent = String(i + 1);
      const arrow = { left: "ArrowLeft", same: "ArrowDown", right: "ArrowRight" }[answer];
      buttons[answer].setAttribute("aria-keyshortcuts", `${arrow} ${i + 1}`);
    });
  }

  function showQuery(query) {
    current = query;
    app.dataset.query = query.query;
    const withSame = (query.answers || []).includes("same");
    buttons.same.hidden = !withSame;
    assignKeys(withSame);
    show("query-view");
    setBusy(false);
    loadClips(query.left, query.right);
  }

  // ---- answers ------------------------------------------------------------------------------
  async function submit(answer) {
    if (busy || stopped || !current || !(current.answers || []).includes(answer)) return;
    const queryId = current.query;
    setBusy(true);
    setStatus("");
    let notice = "";
    for (let attempt = 0; ; attempt++) {
      let response = null;
      try {
        response = await api("/api/answer", {
          method: "POST",
          body: JSON.stringify({ query: queryId, answer }),
        });
      } catch (_) {
        response = null; // network error: send the same answer again
      }
      if (stopped) return;
      if (response && (response.status === 401 || response.status === 403)) return fatal(response);
      if (response && response.ok) {
        try {
          const body = await response.json();
          setProgress(body.answered, body.total);
        } catch (_) {
          /* stored anyway */
        }
        break;
      }
      if (response && response.status >= 400 && response.status < 500) {
        // 409: answered before (another tab?); 404/422: not this participant's current query.
        notice = await errorText(response);
        break;
      }
      const why = response ? `the server answered ${response.status}` : "no connection";
      const wait = backoff(attempt);
      setStatus(`Your answer is not saved yet (${why}); retrying in ${Math.ceil(wait / 1000)} s…`);
      await sleep(wait);
    }
    setStatus(notice ? `Note: ${notice}. Showing the current question.` : "");
    current = null;
    await loadQuery();
  }

  // ---- synchronised clips -------------------------------------------------------------------
  let clipGeneration = 0;

  function other(video) {
    return video === videos.left ? videos.right : videos.left;
  }

  function seek(video, time) {
    if (Math.abs(video.currentTime - time) < 0.01) return;
    video.dataset.selfSeek = "1";
    video.currentTime = time;
  }

  function align(source) {
    const target = other(source);
    if (!target.duration) return;
    const time = Math.min(source.currentTime, target.duration);
    if (Math.abs(target.currentTime - time) > 0.15) seek(target, time);
  }

  function ready(video) {
    return new Promise((resolve) => {
      if (video.readyState >= HTMLMediaElement.HAVE_FUTURE_DATA) return resolve();
      const done = () => {
        video.removeEventListener("canplay", done);
        video.removeEventListener("error", done);
        resolve();
      };
      video.addEventListener("canplay", done);
      video.addEventListener("error", done);
    });
  }

  function pauseVideos() {
    for (const v of Object.values(videos)) v.pause();
  }

  async function playBoth() {
    const generation = clipGeneration;
    pauseVideos();
    await Promise.all(Object.values(videos).map(ready));
    if (generation !== clipGeneration || app.dataset.state !== "query") return;
    for (const v of Object.values(videos)) seek(v, 0);
    try {
      await Promise.all(Object.values(videos).map((v) => v.play()));
    } catch (_) {
      setStatus("The clips did not start by themselves: press Replay (R) to play them.");
    }
  }

  function loadClips(left, right) {
    clipGeneration++;
    for (const [side, url] of [["left", left], ["right", right]]) {
      const v = videos[side];
      if (!url) {
        v.removeAttribute("src");
        v.load();
      } else if (v.getAttribute("src") !== url) {
        v.src = url;
      }
    }
    if (left && right) playBoth();
    else setStatus("This study has no clips to show.");
  }

  for (const v of Object.values(videos)) {
    v.loop = false;
    v.addEventListener("seeked", () => {
      if (v.dataset.selfSeek) {
        delete v.dataset.selfSeek;
        return;
      }
      align(v); // a seek by the viewer (or the browser): bring the other clip along
    });
    v.addEventListener("ended", () => align(v));
    v.addEventListener("timeupdate", () => {
      if (v === videos.left && !v.paused && !videos.right.ended) align(v);
    });
    v.addEventListener("error", () => {
      if (app.dataset.state === "query" && v.getAttribute("src")) {
        setStatus("A clip could not be loaded; reload the page to try again.");
      }
    });
  }

  // ---- input --------------------------------------------------------------------------------
  buttons.left.addEventListener("click", () => submit("left"));
  buttons.right.addEventListener("click", () => submit("right"));
  buttons.same.addEventListener("click", () => submit("same"));
  replayButton.addEventListener("click", () => playBoth());
  startButton.addEventListener("click", () => leaveIntro());
  helpButton.addEventListener("click", () => {
    if (app.dataset.state === "intro") leaveIntro();
    else if (!stopped) showIntro("Back to the question");
  });
  NARROW.addEventListener("change", label);
  label();

  document.addEventListener("keydown", (event) => {
    if (event.ctrlKey || event.altKey || event.metaKey || event.repeat) return;
    if ((event.key === "h" || event.key === "H") && !stopped && !helpButton.hidden) {
      event.preventDefault();
      if (app.dataset.state === "intro") leaveIntro();
      else showIntro("Back to the question");
      return;
    }
    if (app.dataset.state !== "query") return;
    const answer = KEYS[event.key];
    if (answer) {
      event.preventDefault();
      if (answer !== "same" || !buttons.same.hidden) submit(answer);
    } else if (event.key === "r" || event.key === "R") {
      event.preventDefault();
      playBoth();
    }
  });

  if (!token) fatal(null);
  else {
    loadInstructions();
    loadQuery();
  }
})();
