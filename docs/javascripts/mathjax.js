// MathJax reads the math that pymdownx.arithmatex wraps in "arithmatex" elements, and nothing
// else. MathJax itself is served from assets/mathjax (docs/hooks/serve_mathjax.py).
window.MathJax = {
  tex: {
    inline: [["\\(", "\\)"]],
    display: [["\\[", "\\]"]],
    processEscapes: true,
    processEnvironments: true,
  },
  options: {
    ignoreHtmlClass: ".*|",
    processHtmlClass: "arithmatex",
  },
};
