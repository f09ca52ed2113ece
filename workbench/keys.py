"""The page's key shortcuts, kept working where the browser would give a key to a widget."""

import streamlit as st

# After Enter in a text box the focus stays in it, so the next key types there ("alice7"):
# Enter gives the focus back to the page, where the keys are the page's shortcuts.
# After a mouse drag the focus is in the slider's own <input type=range> (react-aria's), and
# Streamlit's shortcut filter ignores every key whose target is an INPUT, a range included: a
# letter or digit pressed there (a range input does nothing with it) is sent on to the page,
# and the focus stays, so the slider's arrow keys, Home and End still move it. A key pressed
# right after the drag is held until the slider's new value has gone to the server (the next
# websocket message after the release, or a second without one: the value did not change), so
# that the button's rerun carries the moved frame (issue 40, items 2 and 3).
KEYS_TO_THE_PAGE = """<script>
(() => {
  if (window.tapKeysToThePage) return;
  window.tapKeysToThePage = true;
  let released = 0, sent = 0, chain = Promise.resolve();
  const send = WebSocket.prototype.send;
  WebSocket.prototype.send = function (data) { sent = performance.now(); return send.call(this, data); };
  const onRange = (e) => e.target instanceof HTMLInputElement && e.target.type === "range";
  const moved = (e) => { if (e.target.closest && e.target.closest("[data-testid=stSlider]")) released = performance.now(); };
  document.addEventListener("pointerup", moved, true);
  document.addEventListener("keyup", (e) => { if (onRange(e) && e.key.length > 1) released = performance.now(); }, true);
  const settled = () => new Promise((done) => {
    const since = released, start = performance.now();
    const poll = () => (sent > since || performance.now() - start > 1000) ? done() : setTimeout(poll, 10);
    poll();
  });
  let entered = null;  // the text box Enter was pressed in, until it has lost the focus
  const toPage = (e) => {
    const box = e.target;
    if (e.type === "keydown" && e.key === "Enter" && box instanceof HTMLInputElement
        && box.type !== "checkbox" && box.type !== "range") {
      entered = box;
      setTimeout(() => { box.blur(); entered = null; }, 0);
      return;
    }
    const key = e.isTrusted && /^[a-z0-9]$/i.test(e.key) && !e.ctrlKey && !e.metaKey
      && !e.altKey;
    const early = key && e.type === "keydown" && box === entered;
    if (early) {  // a key before the blur's turn came (the browser runs input first)
      box.blur();
      entered = null;
    }
    if (key && (onRange(e) || early)) {
      e.stopImmediatePropagation();
      e.preventDefault();
      const again = new KeyboardEvent(e.type, {key: e.key, code: e.code, keyCode: e.keyCode,
        which: e.which, shiftKey: e.shiftKey, repeat: e.repeat, bubbles: true,
        cancelable: true, composed: true});
      chain = chain.then(settled).then(() => document.body.dispatchEvent(again));
    }
  };
  document.addEventListener("keydown", toPage, true);
  document.addEventListener("keyup", toPage, true);
})();
</script>"""


def keys_to_the_page() -> None:
    """Key shortcuts that work right after a text box's Enter or a slider's drag
    (KEYS_TO_THE_PAGE): once per page run, drawing nothing."""
    st.html(KEYS_TO_THE_PAGE, unsafe_allow_javascript=True)
