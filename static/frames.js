// Frames page: the filter form submits itself when a choice changes.
"use strict";
document.addEventListener("DOMContentLoaded", () => {
  const form = document.querySelector("form.filters");
  if (!form) return;
  for (const s of form.querySelectorAll("select")) {
    s.addEventListener("change", () => form.submit());
  }
});
