// Formulas in these pages are written as \( ... \) and \[ ... \] and wrapped by
// pymdownx.arithmatex (generic mode); only those spans are typeset.
window.MathJax = {
  tex: {
    inlineMath: [["\\(", "\\)"]],
    displayMath: [["\\[", "\\]"]],
  },
  options: {
    ignoreHtmlClass: "tex-skip|md-typeset",
    processHtmlClass: "arithmatex",
  },
};
