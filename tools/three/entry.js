// One classic-script bundle of what the archive browser uses from three.js, so its
// pages also run from file:// (where browsers refuse ES module imports).
import * as THREE from "three";
import { GLTFLoader } from "three/examples/jsm/loaders/GLTFLoader.js";
import { OrbitControls } from "three/examples/jsm/controls/OrbitControls.js";

globalThis.MOCAP_THREE = { THREE, GLTFLoader, OrbitControls };
