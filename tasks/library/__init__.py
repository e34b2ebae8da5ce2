"""The paper's ten tasks, one module each (registered by ``mgwarp.tasks._load``), and the parts they share: the cabinet
(``furniture``), compound bodies and grasp yaws (``parts``) and the placing of objects on the table (``layout``)."""
