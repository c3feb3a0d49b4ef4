/* The script of the page `surfacenet view` writes (inlined after the three.js bundle, which
 * defines the global THREE). It reads the material from the JSON in #surfacenet-config
 * (surfacenet_cli/view.py writes it) and shows:
 *   - the material on a plane or a sphere under a flashlight that follows the pointer and an
 *     environment light; tiling 1x/2x/4x;
 *   - the maps side by side, each to full view on click;
 *   - each photo beside a render from its camera and light.
 * Coordinates are the material's: origin its centre, x right, y up, z towards the camera, in
 * plane widths (the plane is 1 wide and height/width high).
 * Colour: the base colour texture is sRGB, every other map non-colour data; three.js shades in
 * linear Rec.709, tone-maps with Khronos PBR Neutral (exposure 1) and writes sRGB.
 * window.surfacenetView is the page's small API (the browser test drives it). */
(function () {
  "use strict";

  const config = JSON.parse(document.getElementById("surfacenet-config").textContent);
  const aspect = config.height / config.width; // plane height per plane width
  const FLASH_HEIGHT = 0.5; // the flashlight's height above the plane, plane widths
  const FLASH_STRENGTH = 1.0; // irradiance at its foot / pi: a white plane there renders as 1
  const SHAPES = ["plane", "sphere"];
  const TILINGS = [1, 2, 4];
  const ENVIRONMENTS = ["studio", "uniform", "none"];
  const ENVIRONMENT_INTENSITY = { studio: 0.4, uniform: 1.0, none: 0.0 };

  const state = {
    shape: "plane", tiling: 1, environment: "studio", flashlight: true,
    light: [0.2, 0.12], yaw: 0, pitch: 0, zoom: 1,
  };
  // The fragment sets the first view: NAME.view.html#shape=sphere&tiling=2&environment=uniform&flashlight=0
  for (const [key, value] of new URLSearchParams(location.hash.slice(1))) {
    if (key === "shape" || key === "environment") state[key] = value;
    else if (key === "tiling") state.tiling = Number(value);
    else if (key === "flashlight") state.flashlight = !["0", "false", "off"].includes(value);
  }
  let frames = 0;
  let drawPending = false;
  let frameWaiters = [];

  const status = document.getElementById("status");
  const canvas = document.getElementById("view");
  document.getElementById("title").textContent = config.name;
  document.getElementById("subtitle").textContent =
    `${config.source} · ${config.width}×${config.height} px` +
    (config.size_cm ? ` · ${config.size_cm} cm wide` : "") + ` · surfacenet ${config.version}`;
  document.getElementById("tone").textContent =
    `Base colour as sRGB; normal, roughness, metallic, ORM as non-colour data. Tone mapping: ${config.tone_mapping}.`;

  function fail(error) {
    const message = `surfacenet view: ${error && error.message ? error.message : error}`;
    status.textContent = message;
    console.error(message);
    throw error;
  }

  // --- renderer, scene, lights ------------------------------------------------------------------

  const renderer = new THREE.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true });
  renderer.setPixelRatio(Math.min(window.devicePixelRatio || 1, 2));
  renderer.outputColorSpace = THREE.SRGBColorSpace;
  renderer.toneMapping = THREE.NeutralToneMapping;
  renderer.toneMappingExposure = 1.0;

  const scene = new THREE.Scene();
  scene.background = new THREE.Color(0x303134);
  const camera = new THREE.PerspectiveCamera(30, 1, 0.01, 100);
  const holder = new THREE.Group();
  scene.add(holder);

  const pmrem = new THREE.PMREMGenerator(renderer);
  // The studio light is a PMREM of three's room scene, made when first shown: on a CPU
  // (SwiftShader) that takes seconds. Uniform white needs no filtering: a PMREM-format cube
  // (as PMREMGenerator allocates it) cleared to radiance 1 at every level is exact.
  const environments = { none: null };
  function uniformEnvironment() {
    const size = 16;
    const target = new THREE.WebGLCubeRenderTarget(size, {
      minFilter: THREE.LinearMipmapLinearFilter, generateMipmaps: false, type: THREE.HalfFloatType,
      colorSpace: THREE.LinearSRGBColorSpace, depthBuffer: false,
    });
    for (let lod = 0; size >> lod >= 8; lod += 1) target.texture.mipmaps.push({ width: size >> lod, height: size >> lod });
    target.texture.isPMREMTexture = true;
    const clearColour = renderer.getClearColor(new THREE.Color());
    const clearAlpha = renderer.getClearAlpha();
    renderer.setClearColor(new THREE.Color(1, 1, 1), 1);
    for (let lod = 0; lod < target.texture.mipmaps.length; lod += 1) {
      for (let face = 0; face < 6; face += 1) {
        renderer.setRenderTarget(target, face, lod);
        renderer.clear(true, false, false);
      }
    }
    renderer.setRenderTarget(null);
    renderer.setClearColor(clearColour, clearAlpha);
    return target.texture;
  }
  function environment(name) {
    if (!(name in environments)) {
      environments[name] = name === "uniform" ? uniformEnvironment()
        : pmrem.fromScene(new THREE.RoomEnvironment(), 0.04, 0.1, 100, { size: 64 }).texture;
    }
    return environments[name];
  }

  const flashlight = new THREE.PointLight(0xffffff, FLASH_STRENGTH * Math.PI * FLASH_HEIGHT ** 2, 0, 2);
  scene.add(flashlight);

  // --- the material -----------------------------------------------------------------------------

  const loader = new THREE.TextureLoader();
  const textures = {};

  async function loadTexture(slot) {
    const entry = config.maps[slot];
    const texture = await loader.loadAsync(entry.uri);
    texture.colorSpace = entry.colour === "srgb" ? THREE.SRGBColorSpace : THREE.NoColorSpace;
    texture.wrapS = texture.wrapT = THREE.RepeatWrapping;
    texture.anisotropy = renderer.capabilities.getMaxAnisotropy();
    texture.name = entry.file;
    textures[slot] = texture;
    return texture;
  }

  async function makeMaterial() {
    await Promise.all(Object.keys(config.maps).map(loadTexture));
    const params = { map: textures.basecolor, normalMap: textures.normal, roughness: 1.0, metalness: 0.0 };
    if (textures.orm) {
      // glTF packing, which three reads as such: R occlusion, G roughness, B metallic.
      Object.assign(params, { roughnessMap: textures.orm, metalnessMap: textures.orm, aoMap: textures.orm,
        metalness: 1.0 });
    } else {
      params.roughnessMap = textures.roughness; // grey: G = the value
      if (textures.metallic) Object.assign(params, { metalnessMap: textures.metallic, metalness: 1.0 });
    }
    const material = new THREE.MeshStandardMaterial(params);
    material.normalScale.set(1, 1); // OpenGL (+Y up) normal maps, as capture writes them
    return material;
  }

  // --- drawing ----------------------------------------------------------------------------------

  function fitCamera() {
    const width = canvas.clientWidth || 1;
    const height = canvas.clientHeight || 1;
    renderer.setSize(width, height, false);
    camera.aspect = width / height;
    const half = Math.max(aspect / 2, 0.5 / camera.aspect) * 1.12 / state.zoom;
    const distance = half / Math.tan(THREE.MathUtils.degToRad(camera.fov / 2)) + 0.5;
    camera.position.set(0, 0, distance);
    camera.lookAt(0, 0, 0);
    camera.near = distance / 100;
    camera.far = distance * 10;
    camera.updateProjectionMatrix();
  }

  function applyState() {
    for (const shape of SHAPES) meshes[shape].visible = shape === state.shape;
    const u = state.shape === "sphere" ? 2 * state.tiling : state.tiling; // square texels on the sphere
    for (const texture of Object.values(textures)) texture.repeat.set(u, state.tiling);
    scene.environment = environment(state.environment);
    scene.environmentIntensity = ENVIRONMENT_INTENSITY[state.environment];
    flashlight.visible = state.flashlight;
    flashlight.position.set(state.light[0], state.light[1], FLASH_HEIGHT);
    holder.rotation.set(state.pitch, state.yaw, 0);
    const form = document.getElementById("controls");
    form.elements.flashlight.checked = state.flashlight;
    form.elements.environment.value = state.environment;
    for (const input of form.querySelectorAll("input[type=radio]")) {
      input.checked = String(state[input.name]) === input.value;
    }
  }

  function draw() {
    drawPending = false;
    applyState();
    renderer.render(scene, camera);
    frames += 1;
    const waiters = frameWaiters;
    frameWaiters = [];
    for (const resolve of waiters) resolve(frames);
  }

  function requestDraw() {
    if (!drawPending) {
      drawPending = true;
      requestAnimationFrame(draw);
    }
  }

  // Resolves once a frame with the current state is drawn and handed to the compositor.
  function nextFrame() {
    return new Promise((resolve) => {
      frameWaiters.push(resolve);
      requestDraw();
    }).then((n) => new Promise((resolve) => requestAnimationFrame(() => resolve(n))));
  }

  // --- the photos and their renders ---------------------------------------------------------------

  function renderPhotos(material) {
    const box = document.getElementById("photos");
    if (!config.photos.length) {
      document.getElementById("photos-section").hidden = true;
      return;
    }
    const photoRenderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
    photoRenderer.outputColorSpace = THREE.SRGBColorSpace;
    photoRenderer.toneMapping = THREE.NeutralToneMapping;
    const photoScene = new THREE.Scene();
    photoScene.background = new THREE.Color(0, 0, 0);
    photoScene.add(new THREE.Mesh(meshes.plane.geometry, material));
    const lamp = new THREE.PointLight(0xffffff, 1, 0, 2);
    photoScene.add(lamp);
    for (const texture of Object.values(textures)) texture.repeat.set(1, 1);
    for (const photo of config.photos) {
      const figure = document.createElement("figure");
      const pair = document.createElement("div");
      pair.className = "pair";
      const width = 600;
      const height = Math.max(1, Math.round(width * photo.height / photo.width));
      if (photo.uri) {
        const img = document.createElement("img");
        img.src = photo.uri;
        img.alt = photo.name;
        pair.appendChild(img);
      } else {
        const missing = document.createElement("div");
        missing.className = "missing";
        missing.style.aspectRatio = `${photo.width} / ${photo.height}`;
        missing.textContent = `${photo.name}: not found (surfacenet view --input PHOTO shows it)`;
        pair.appendChild(missing);
      }
      photoRenderer.setSize(width, height, false);
      const view = new THREE.PerspectiveCamera(photo.fov_deg, width / height, 0.001, 1000);
      view.position.fromArray(photo.camera);
      view.up.set(0, 1, 0);
      view.lookAt(0, 0, 0);
      lamp.position.fromArray(photo.light);
      lamp.intensity = photo.exposure * Math.PI * lamp.position.lengthSq();
      photoRenderer.render(photoScene, view);
      const out = document.createElement("canvas");
      out.width = width;
      out.height = height;
      out.getContext("2d").drawImage(photoRenderer.domElement, 0, 0);
      out.title = "render from the photo's camera and light";
      pair.appendChild(out);
      const caption = document.createElement("figcaption");
      caption.textContent = `${photo.name} · render from its camera and light · ${photo.light_source}` +
        ` · exposure ${photo.exposure.toFixed(2)}`;
      if (photo.excluded) {
        const tag = document.createElement("span");
        tag.className = "excluded";
        tag.textContent = " · excluded from the fit";
        caption.appendChild(tag);
      }
      figure.append(pair, caption);
      box.appendChild(figure);
    }
    photoRenderer.dispose();
  }

  // --- the map strip and full view ----------------------------------------------------------------

  function showMaps() {
    const box = document.getElementById("maps");
    const full = document.getElementById("full");
    for (const entry of config.strip) {
      const figure = document.createElement("figure");
      const img = document.createElement("img");
      img.src = entry.uri;
      img.alt = entry.name;
      img.addEventListener("click", () => {
        full.querySelector("img").src = entry.uri;
        full.querySelector("p").textContent = `${entry.file} (${entry.colour})`;
        full.hidden = false;
      });
      const caption = document.createElement("figcaption");
      caption.textContent = `${entry.name} · ${entry.colour}`;
      figure.append(img, caption);
      box.appendChild(figure);
    }
    full.addEventListener("click", () => { full.hidden = true; });
    window.addEventListener("keydown", (event) => { if (event.key === "Escape") full.hidden = true; });
  }

  // --- interaction ------------------------------------------------------------------------------

  const raycaster = new THREE.Raycaster();
  const ground = new THREE.Plane(new THREE.Vector3(0, 0, 1), 0);
  let drag = null;

  function pointOnPlane(event) {
    const rect = canvas.getBoundingClientRect();
    const ndc = new THREE.Vector2(((event.clientX - rect.left) / rect.width) * 2 - 1,
      -((event.clientY - rect.top) / rect.height) * 2 + 1);
    raycaster.setFromCamera(ndc, camera);
    const hit = new THREE.Vector3();
    return raycaster.ray.intersectPlane(ground, hit) ? hit : null;
  }

  function listen() {
    canvas.addEventListener("pointermove", (event) => {
      if (drag) {
        state.yaw = drag.yaw + (event.clientX - drag.x) * 0.01;
        state.pitch = Math.max(-1.5, Math.min(1.5, drag.pitch + (event.clientY - drag.y) * 0.01));
      } else {
        const hit = pointOnPlane(event);
        if (hit) state.light = [hit.x, hit.y];
      }
      requestDraw();
    });
    canvas.addEventListener("pointerdown", (event) => {
      drag = { x: event.clientX, y: event.clientY, yaw: state.yaw, pitch: state.pitch };
      canvas.setPointerCapture(event.pointerId);
    });
    canvas.addEventListener("pointerup", () => { drag = null; });
    canvas.addEventListener("dblclick", () => {
      Object.assign(state, { yaw: 0, pitch: 0, zoom: 1 });
      fitCamera();
      requestDraw();
    });
    canvas.addEventListener("wheel", (event) => {
      event.preventDefault();
      state.zoom = Math.max(0.5, Math.min(8, state.zoom * Math.exp(-event.deltaY * 0.001)));
      fitCamera();
      requestDraw();
    }, { passive: false });
    const form = document.getElementById("controls");
    form.addEventListener("change", () => {
      const values = new FormData(form);
      set({ shape: values.get("shape"), tiling: Number(values.get("tiling")),
        environment: values.get("environment"), flashlight: form.elements.flashlight.checked });
    });
    new ResizeObserver(() => { fitCamera(); requestDraw(); }).observe(canvas);
  }

  // --- the API ----------------------------------------------------------------------------------

  function checked(next) {
    if (!SHAPES.includes(next.shape)) throw new Error(`shape must be one of ${SHAPES}, got ${next.shape}`);
    if (!TILINGS.includes(next.tiling)) throw new Error(`tiling must be one of ${TILINGS}, got ${next.tiling}`);
    if (!ENVIRONMENTS.includes(next.environment)) {
      throw new Error(`environment must be one of ${ENVIRONMENTS}, got ${next.environment}`);
    }
    if (!(Array.isArray(next.light) && next.light.length === 2 && next.light.every(Number.isFinite))) {
      throw new Error(`light must be [x, y], got ${next.light}`);
    }
    return next;
  }

  // Change the view (any of shape, tiling, environment, flashlight, light: [x, y] the
  // flashlight's foot point); resolves with the state once it is drawn.
  function set(options) {
    Object.assign(state, checked(Object.assign({}, state, options)));
    fitCamera();
    return nextFrame().then(() => Object.assign({}, state));
  }

  // Where a point of the material (x, y, z in plane widths) is on the page, in CSS pixels.
  function project(point) {
    const v = new THREE.Vector3().fromArray(point);
    holder.updateMatrixWorld();
    v.applyMatrix4(holder.matrixWorld).project(camera);
    const rect = canvas.getBoundingClientRect();
    return [rect.left + (v.x + 1) / 2 * rect.width, rect.top + (1 - v.y) / 2 * rect.height];
  }

  const meshes = {};
  const ready = (async () => {
    checked(state);
    const material = await makeMaterial();
    meshes.plane = new THREE.Mesh(new THREE.PlaneGeometry(1, aspect), material);
    meshes.sphere = new THREE.Mesh(new THREE.SphereGeometry(0.5, 128, 64), material);
    holder.add(meshes.plane, meshes.sphere);
    showMaps();
    renderPhotos(material);
    listen();
    fitCamera();
    const n = await nextFrame();
    document.body.dataset.ready = "1";
    return { frames: n };
  })().catch(fail);

  window.surfacenetView = {
    ready,
    set,
    project,
    state: () => Object.assign({}, state),
    frames: () => frames,
    aspect,
    flashHeight: FLASH_HEIGHT,
    toneMapping: config.tone_mapping,
    textures: () => Object.fromEntries(Object.entries(textures).map(([k, t]) => [k, t.colorSpace])),
  };
})();
