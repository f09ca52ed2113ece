"""The page's key shortcuts, kept working where the browser would give a key to a widget."""

import streamlit as st

# After Enter in a text box the focus stays in it, so the next key types there ("alice7"):
# Enter gives the focus back to the page, where the keys are the page's shortcuts.
KEYS_TO_THE_PAGE = """<script>
(() => {
  if (window.tapKeysToThePage) return;
  window.tapKeysToThePage = true;
  document.addEventListener("keydown", (e) => {
    const box = e.target;
    if (e.key === "Enter" && box instanceof HTMLInputElement && box.type !== "checkbox") {
      setTimeout(() => box.blur(), 0);
    }
  }, true);
})();
</script>"""


def keys_to_the_page() -> None:
    """Key shortcuts that work right after a text box's Enter (KEYS_TO_THE_PAGE): once per
    page run, drawing nothing."""
    st.html(KEYS_TO_THE_PAGE, unsafe_allow_javascript=True)
