// A form built from the OpenAPI schema of a request body: every field with its label,
// description, bounds and default, taken from /openapi.json (nothing hard-coded).
import { el } from "./scene.js";

export function resolve(openapi, schema) {
  let s = schema;
  const seen = new Set();
  while (s && s.$ref && !seen.has(s.$ref)) {
    seen.add(s.$ref);
    s = s.$ref.replace(/^#\//, "").split("/").reduce((o, k) => o[k], openapi);
  }
  return s;
}

function bounds(s) {
  const lo = s.minimum ?? s.exclusiveMinimum;
  const hi = s.maximum ?? s.exclusiveMaximum;
  if (lo === undefined && hi === undefined) return "";
  const l = lo === undefined ? "(−∞" : `${s.minimum !== undefined ? "[" : "("}${lo}`;
  const h = hi === undefined ? "∞)" : `${hi}${s.maximum !== undefined ? "]" : ")"}`;
  return `${l}, ${h}`;
}

function nonNull(s) {
  if (s.anyOf) {
    const rest = s.anyOf.filter((x) => x.type !== "null");
    if (rest.length === 1) return { ...rest[0], nullable: true, title: s.title, description: s.description, default: s.default };
  }
  return s;
}

/**
 * Build the form fields of `schema` into `container`. Returns a `collect()` function
 * that reads the inputs back as a body holding only what differs from the defaults
 * (omitted fields take their defaults on the server).
 */
export function buildForm(openapi, schema, container, { overrides = {}, choices = {} } = {}) {
  const readers = [];
  walk(openapi, resolve(openapi, schema), [], container, readers, overrides, choices);
  return () => {
    const body = {};
    const errors = [];
    for (const read of readers) {
      const r = read();
      if (r.error) errors.push(r.error);
      else if (r.set) setPath(body, r.path, r.value);
    }
    return { body, errors };
  };
}

function setPath(obj, path, value) {
  let o = obj;
  for (const k of path.slice(0, -1)) o = o[k] ??= {};
  o[path[path.length - 1]] = value;
}

function humanize(name, title) {
  return title || name.replace(/_/g, " ");
}

function walk(openapi, schema, path, container, readers, overrides, choices) {
  const props = schema.properties || {};
  const required = new Set(schema.required || []);
  for (const [name, raw] of Object.entries(props)) {
    const here = [...path, name];
    const s = nonNull(resolve(openapi, raw));
    if (s.type === "object" && s.properties) {
      const group = el("details", { "data-section": here.join(".") });
      group.append(el("summary", { text: `${here.join(".")} — ${s.title || name}` }));
      const fs = el("fieldset", {}, el("legend", { class: "hint", text: (s.description || "").split("\n")[0] }));
      group.append(fs);
      container.append(group);
      walk(openapi, s, here, fs, readers, overrides, choices);
      continue;
    }
    readers.push(field(openapi, s, here, container, required.has(name), overrides, choices));
  }
}

function field(openapi, s, path, container, required, overrides, choices) {
  const dotted = path.join(".");
  const id = `f-${dotted}`;
  const hintId = `${id}-hint`;
  const def = s.default;
  const start = overrides[dotted] ?? def;
  const hint = [s.description, bounds(s) && `range ${bounds(s)}`, def !== undefined && `default ${JSON.stringify(def)}`,
    s.nullable && "empty = none"].filter(Boolean).join(" · ");
  const label = el("label", { for: id, text: `${humanize(path[path.length - 1], s.title)}${required ? " (required)" : ""}` });
  const help = el("p", { class: "hint", id: hintId, text: hint });
  const wrap = el("div", { class: "field", "data-field": dotted });
  const changed = (value) => JSON.stringify(value) !== JSON.stringify(def) || required;

  if (s.type === "boolean") {
    const input = el("input", { id, name: dotted, type: "checkbox", "aria-describedby": hintId });
    input.checked = Boolean(start);
    wrap.append(el("label", { class: "check", for: id }, input, humanize(path[path.length - 1], s.title)), help);
    container.append(wrap);
    return () => ({ path, value: input.checked, set: changed(input.checked) });
  }
  const options = choices[dotted] || s.enum;
  if (options) {
    const select = el("select", { id, name: dotted, "aria-describedby": hintId, required });
    for (const o of options) select.append(el("option", { value: o, text: o }));
    if (start !== undefined && options.includes(start)) select.value = start;
    wrap.append(label, select, help);
    container.append(wrap);
    return () => ({ path, value: select.value, set: changed(select.value) });
  }
  if (s.type === "array" && s.prefixItems) {
    const group = el("div", { class: "tuple", role: "group", "aria-labelledby": `${id}-label` });
    label.id = `${id}-label`;
    label.setAttribute("for", `${id}.0`);
    const inputs = s.prefixItems.map((item, i) => {
      const it = resolve(openapi, item);
      const input = numberInput(it, `${id}.${i}`, `${dotted}.${i}`, hintId, (start || [])[i]);
      input.setAttribute("aria-label", `${humanize(path[path.length - 1], s.title)} ${i + 1}`);
      group.append(input);
      return [input, it];
    });
    wrap.append(label, group, help);
    container.append(wrap);
    return () => {
      const values = [];
      for (const [i, [input, it]] of inputs.entries()) {
        const r = readNumber(input, it, `${dotted}.${i}`);
        if (r.error) return { error: r.error };
        values.push(r.value);
      }
      return { path, value: values, set: changed(values) };
    };
  }
  if (s.type === "integer" || s.type === "number") {
    const input = numberInput(s, id, dotted, hintId, start);
    if (required) input.required = true;
    wrap.append(label, input, help);
    container.append(wrap);
    return () => {
      if (input.value.trim() === "" && s.nullable) return { path, value: null, set: false };
      const r = readNumber(input, s, dotted);
      return r.error ? r : { path, value: r.value, set: changed(r.value) };
    };
  }
  // strings (and anything else): a text input with the schema's pattern and length
  const input = el("input", { id, name: dotted, type: "text", "aria-describedby": hintId, required,
    pattern: s.pattern ? s.pattern.replace(/^\^|\$$/g, "") : undefined, maxlength: s.maxLength });
  input.value = start ?? "";
  wrap.append(label, input, help);
  container.append(wrap);
  return () => {
    if (input.value === "" && !required) return { path, value: null, set: false };
    return { path, value: input.value, set: changed(input.value) };
  };
}

function numberInput(s, id, name, hintId, value) {
  const input = el("input", { id, name, type: "number", inputmode: s.type === "integer" ? "numeric" : "decimal",
    "aria-describedby": hintId, step: s.type === "integer" ? "1" : "any",
    min: s.minimum ?? s.exclusiveMinimum, max: s.maximum ?? s.exclusiveMaximum });
  if (value !== undefined && value !== null) input.value = String(value);
  return input;
}

function readNumber(input, s, dotted) {
  const text = input.value.trim();
  if (text === "") return { error: `${dotted}: enter a number` };
  const v = Number(text);
  if (!Number.isFinite(v)) return { error: `${dotted}: ${JSON.stringify(text)} is not a number` };
  if (s.type === "integer" && !Number.isInteger(v)) return { error: `${dotted}: must be a whole number` };
  // The bounds are the server's to enforce (its 422 names the field); they are shown
  // beside each input and set as min/max so the browser hints at them too.
  return { value: v };
}
