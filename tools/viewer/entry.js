// The three.js build of the page `surfacenet view` writes: three's WebGL renderer and the room
// environment (for the "studio" light), bundled by `npm run build` into dist/three.iife.js, a
// classic script that defines the global THREE. The page inlines it, so it needs no server, no
// ES-module loading from file:// and no network.
export * from "three";
export { RoomEnvironment } from "three/addons/environments/RoomEnvironment.js";
