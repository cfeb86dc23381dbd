"""Robot side: wrench estimate and jamming reflex (the impedance law lives in the scene's
actuators, see excavrl.scene.bucket)."""
